"""Behaviour of the four games, checked with scripted policies.

Hand-written scenarios override a batch's hidden state; Monte-Carlo checks use
large batches but never build MNIST images (the scripted policies read the hidden
state in place of a perfect digit classifier).
"""

from __future__ import annotations

import itertools
from fractions import Fraction
from math import sqrt

import pytest
import torch

from protocolscope import GAMES, ProtocolscopeError, make_game
from protocolscope.games.base import sample_legal
from protocolscope.games.colour_digit import colour_digit_reward

ALL_GAMES = ("switch", "colour-digit", "multi-step", "parity", "lewis")


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def sign(x: int) -> int:
    """(-1)^x for an integer x."""
    return 1 - 2 * (x % 2)


def no_actions(batch, game) -> torch.Tensor:
    return torch.zeros(batch.size, game.n_agents, dtype=torch.long)


# ====================================================================== switch
def switch_batch(game, rooms: list[list[int]]):
    """A batch whose room schedule is ``rooms`` (one list of T room indices per episode)."""
    n, steps = game.n_agents, game.n_steps
    batch = game.reset(len(rooms), gen())
    room = torch.tensor(rooms)
    in_room = torch.zeros(len(rooms), steps, n, dtype=torch.bool)
    visited = torch.zeros(len(rooms), steps, n, dtype=torch.bool)
    for b, seq in enumerate(rooms):
        seen: set[int] = set()
        for t, r in enumerate(seq):
            in_room[b, t, r] = True
            seen.add(r)
            visited[b, t, sorted(seen)] = True
    batch.state.update(room=room, in_room=in_room, visited=visited)
    return batch


def test_switch_default_horizon_and_override():
    assert make_game("switch").n_agents == 3
    assert make_game("switch", n_agents=3).n_steps == 6
    assert make_game("switch", n_agents=4).n_steps == 10
    assert make_game("switch", n_agents=5).n_steps == 14
    assert make_game("switch", n_agents=2).n_steps == 2
    game = make_game("switch", n_agents=4, n_steps=7)
    assert game.n_steps == 7
    assert game.config() == {"n_agents": 4, "n_steps": 7}
    batch = game.reset(5, gen())
    assert batch.state["room"].shape == (5, 7)
    assert batch.state["in_room"].shape == (5, 7, 4)
    assert (game.n_actions, game.message_bits, game.obs_kind, game.obs_size) == (
        2, 1, "discrete", 2)


def test_switch_observation_is_in_room():
    game = make_game("switch", n_agents=4)
    batch = game.reset(200, gen(1))
    room = batch.state["room"]
    assert room.min() >= 0 and room.max() < 4
    for t in range(game.n_steps):
        obs = game.observe(batch, t)
        assert obs.dtype == torch.long and obs.shape == (200, 4)
        assert torch.equal(obs.sum(dim=1), torch.ones(200, dtype=torch.long))
        assert torch.equal(obs.argmax(dim=1), room[:, t])
    # every agent turns up somewhere: the room is drawn over all n agents
    assert set(room.flatten().tolist()) == {0, 1, 2, 3}


def test_switch_visited_is_cumulative_or_of_in_room():
    game = make_game("switch", n_agents=3)
    batch = game.reset(100, gen(2))
    in_room, visited = batch.state["in_room"], batch.state["visited"]
    assert visited.dtype == torch.bool and visited.shape == in_room.shape
    acc = torch.zeros(100, 3, dtype=torch.bool)
    for t in range(game.n_steps):
        acc = acc | in_room[:, t]
        assert torch.equal(visited[:, t], acc)


def test_switch_bulb_routing():
    game = make_game("switch", n_agents=3)
    batch = game.reset(64, gen(3))
    room = batch.state["room"].tolist()
    g = gen(4)
    sent = torch.rand(64, 3, 1, generator=g)  # distinct values identify the sender
    assert torch.equal(game.receive(batch, 0, None), torch.zeros(64, 3, 1))
    assert torch.equal(game.receive(batch, 0, sent), torch.zeros(64, 3, 1))  # day 1: bulb off
    for t in range(1, game.n_steps):
        got = game.receive(batch, t, sent)
        assert got.shape == (64, 3, 1)
        for b in range(64):
            for agent in range(3):
                want = float(sent[b, room[b][t - 1], 0]) if agent == room[b][t] else 0.0
                assert float(got[b, agent, 0]) == want
        sent = torch.rand(64, 3, 1, generator=g)


def test_switch_bulb_scenario():
    """Only yesterday's visitor's message counts, and only today's visitor sees it."""
    game = make_game("switch", n_agents=3)
    batch = switch_batch(game, [[0, 1, 1, 2, 0, 0]])
    # yesterday agent 0 was in the room and switched the bulb on; the others "sent" 0
    sent = torch.tensor([[[1.0], [0.0], [0.0]]])
    assert game.receive(batch, 1, sent).flatten().tolist() == [0.0, 1.0, 0.0]
    # day 3 (t=2): agent 1 was in the room yesterday and left it off; agent 0's 1 is ignored
    assert game.receive(batch, 2, sent).flatten().tolist() == [0.0, 0.0, 0.0]
    sent = torch.tensor([[[0.0], [1.0], [1.0]]])
    assert game.receive(batch, 3, sent).flatten().tolist() == [0.0, 0.0, 1.0]


def test_switch_receive_is_differentiable():
    game = make_game("switch", n_agents=4)
    batch = game.reset(32, gen(5))
    room = batch.state["room"]
    for t in range(1, game.n_steps):
        sent = torch.rand(32, 4, 1, generator=gen(t)).requires_grad_()
        weights = torch.rand(32, 4, 1, generator=gen(100 + t))
        (game.receive(batch, t, sent) * weights).sum().backward()
        want = torch.zeros(32, 4, 1)
        rows = torch.arange(32)
        want[rows, room[:, t - 1], 0] = weights[rows, room[:, t], 0]
        assert torch.allclose(sent.grad, want)


def test_switch_action_mask():
    game = make_game("switch", n_agents=3)
    batch = game.reset(50, gen(6))
    for t in range(game.n_steps):
        mask = game.action_mask(batch, t)
        assert mask.dtype == torch.bool and mask.shape == (50, 3, 2)
        assert mask[..., 0].all()  # None is always legal
        assert torch.equal(mask[..., 1], batch.state["in_room"][:, t])  # Tell only in the room


def test_switch_tell_reward_scenarios():
    game = make_game("switch", n_agents=3)
    rooms = [[0, 1, 2, 2, 2, 2]] * 6
    for day in range(6):
        batch = switch_batch(game, [rooms[0]])
        for t in range(day):
            reward, terminal = game.step(batch, t, no_actions(batch, game))
            assert reward.item() == 0.0 and not terminal.item()
        actions = batch.state["in_room"][:, day].long()  # the visitor says Tell
        reward, terminal = game.step(batch, day, actions)
        # agent 2 first enters on day 3 (t=2): telling that very day already wins
        assert reward.item() == (1.0 if day >= 2 else -1.0)
        assert terminal.item() and batch.done.item()


def test_switch_tell_reward_matches_rule():
    game = make_game("switch", n_agents=3)
    for day in range(game.n_steps):
        batch = game.reset(300, gen(7))
        room = batch.state["room"].tolist()
        for t in range(day):
            game.step(batch, t, no_actions(batch, game))
        actions = batch.state["in_room"][:, day].long()
        reward, terminal = game.step(batch, day, actions)
        want = [1.0 if set(seq[: day + 1]) == {0, 1, 2} else -1.0 for seq in room]
        assert reward.tolist() == want
        assert terminal.all()
        # after the Tell nothing more happens, whatever the agents do
        for t in range(day + 1, game.n_steps):
            reward, terminal = game.step(batch, t, batch.state["in_room"][:, t].long())
            assert not reward.any() and not terminal.any()
        assert batch.done.all()


def test_switch_none_is_unrewarded_and_episode_ends_at_T():
    game = make_game("switch", n_agents=4, n_steps=5)
    batch = game.reset(40, gen(8))
    for t in range(5):
        reward, terminal = game.step(batch, t, no_actions(batch, game))
        assert not reward.any()
        assert terminal.all() == (t == 4) and terminal.any() == (t == 4)
    assert batch.done.all()


def test_switch_tell_outside_the_room_is_ignored():
    game = make_game("switch", n_agents=3)
    batch = game.reset(40, gen(9))
    for t in range(game.n_steps - 1):
        outside = (~batch.state["in_room"][:, t]).long()  # illegal Tells only
        reward, terminal = game.step(batch, t, outside)
        assert not reward.any() and not terminal.any()


def test_switch_records_messages_until_termination():
    game = make_game("switch", n_agents=3)
    batch = switch_batch(game, [[0, 1, 2, 0, 1, 2], [0, 0, 0, 0, 0, 0]])
    for t in range(6):
        actions = torch.zeros(2, 3, dtype=torch.long)
        if t == 2:
            actions[0, 2] = 1  # episode 0 ends on day 3 with a win
        reward, _ = game.step(batch, t, actions, torch.ones(2, 3, 1))
        if t == 2:
            assert reward.tolist() == [1.0, 0.0]
    messages = batch.state["messages"]
    assert messages.shape == (2, 6, 3, 1)
    assert messages[0, :3].eq(1).all() and not messages[0, 3:].any()
    assert messages[1].eq(1).all()


def brute_force_cover(n: int, steps: int) -> float:
    hits = sum(len(set(seq)) == n for seq in itertools.product(range(n), repeat=steps))
    return hits / n**steps


def test_switch_oracle_exact_values():
    assert make_game("switch", n_agents=3).oracle_reward() == pytest.approx(540 / 729, abs=1e-12)
    assert make_game("switch", n_agents=3).oracle_reward() == pytest.approx(0.7407, abs=1e-4)
    n4 = make_game("switch", n_agents=4).oracle_reward()
    assert n4 == pytest.approx((4**10 - 4 * 3**10 + 6 * 2**10 - 4) / 4**10, abs=1e-12)
    assert n4 == pytest.approx(0.7806, abs=1e-4)
    assert make_game("switch", n_agents=3, n_steps=2).oracle_reward() == pytest.approx(0.0)
    assert make_game("switch", n_agents=2).oracle_reward() == pytest.approx(0.5)
    for n, steps in [(2, 1), (2, 5), (3, 3), (3, 6), (4, 4), (4, 6)]:
        game = make_game("switch", n_agents=n, n_steps=steps)
        assert game.oracle_reward() == pytest.approx(brute_force_cover(n, steps), abs=1e-12)


def _cover_by_counting(n: int, steps: int) -> Fraction:
    """P(all n prisoners have been in the room after ``steps`` days), counted exactly day
    by day: the number of distinct visitors is a Markov chain (k -> k with k/n, k -> k + 1
    with (n - k)/n); no inclusion-exclusion."""
    p = [Fraction(0)] * (n + 1)
    p[0] = Fraction(1)
    for _ in range(steps):
        nxt = [Fraction(0)] * (n + 1)
        for k, pk in enumerate(p):
            if pk:
                nxt[k] += pk * Fraction(k, n)
                if k < n:
                    nxt[k + 1] += pk * Fraction(n - k, n)
        p = nxt
    return p[n]


def test_switch_n5_oracle_against_a_count_and_brute_force():
    """Issue 43: the normalisation of Switch n = 5 (T = 4n - 6 = 14 days)."""
    game = make_game("switch", n_agents=5)
    assert game.n_steps == 14
    exact = _cover_by_counting(5, 14)
    assert game.oracle_reward() == pytest.approx(float(exact), abs=1e-12)
    assert exact == Fraction(192360168, 244140625)  # 0.78791
    assert exact == Fraction(5**14 - 5 * 4**14 + 10 * 3**14 - 10 * 2**14 + 5, 5**14)
    for steps in (5, 6, 7):  # every sequence of days, enumerated
        short = make_game("switch", n_agents=5, n_steps=steps)
        assert short.oracle_reward() == pytest.approx(brute_force_cover(5, steps), abs=1e-12)
        assert brute_force_cover(5, steps) == pytest.approx(float(_cover_by_counting(5, steps)))


@pytest.mark.parametrize("n", [3, 4, 5])
def test_switch_oracle_monte_carlo(n):
    """Tell on the first day everyone has visited (read from the hidden state)."""
    game = make_game("switch", n_agents=n)
    episodes = 100_000
    batch = game.reset(episodes, gen(10 + n))
    total = torch.zeros(episodes)
    for t in range(game.n_steps):
        mask = game.action_mask(batch, t)
        everyone = batch.state["visited"][:, t].all(dim=1, keepdim=True)
        actions = (batch.state["in_room"][:, t] & everyone).long()
        assert mask.gather(2, actions.unsqueeze(-1)).all()  # the policy only plays legal moves
        reward, _ = game.step(batch, t, actions)
        total += reward
    assert total.min() >= 0  # it never Tells too early
    p = game.oracle_reward()
    assert abs(total.mean().item() - p) < 5 * sqrt(p * (1 - p) / episodes)


# ================================================================ colour-digit
def test_colour_digit_reward_table():
    combos = list(itertools.product((0, 1), repeat=6))  # c1 c2 p1 p2 u1 u2
    assert len(combos) == 64
    k = torch.randint(0, 5, (64, 2), generator=gen(20))
    colours = torch.tensor([[c[0], c[1]] for c in combos])
    parities = torch.tensor([[c[2], c[3]] for c in combos])
    actions = torch.tensor([[c[4], c[5]] for c in combos])
    digits = parities + 2 * k  # any digit of that parity
    want = []
    for c1, c2, p1, p2, u1, u2 in combos:
        r1 = 2 * sign(u1 + c1 + p2) + sign(u1 + p1 + c2)
        r2 = 2 * sign(u2 + c2 + p1) + sign(u2 + p2 + c1)
        want.append(float(r1 + r2))
    assert colour_digit_reward(actions, colours, digits).tolist() == want

    game = make_game("colour-digit")
    batch = game.reset(64, gen(21))
    batch.state["colours"], batch.state["digits"] = colours, digits
    reward, terminal = game.step(batch, 0, torch.zeros(64, 2, dtype=torch.long))
    assert not reward.any() and not terminal.any()
    reward, terminal = game.step(batch, 1, actions)
    assert reward.tolist() == want and terminal.all()


def test_colour_digit_oracle_is_four_exactly():
    best = []
    for c1, c2, p1, p2 in itertools.product((0, 1), repeat=4):
        best.append(max(
            2 * sign(u1 + c1 + p2) + sign(u1 + p1 + c2)
            + 2 * sign(u2 + c2 + p1) + sign(u2 + p2 + c1)
            for u1, u2 in itertools.product((0, 1), repeat=2)
        ))
    assert sum(best) / len(best) == 4.0
    assert make_game("colour-digit").oracle_reward() == 4.0


def colour_digit_return(game, episodes, seed, send, act):
    """Mean reward of a scripted protocol: ``send(state)`` bits, then ``act(state, incoming)``."""
    batch = game.reset(episodes, gen(seed))
    state = batch.state
    zeros = torch.zeros(episodes, 2, dtype=torch.long)
    sent = send(state).float().unsqueeze(-1)
    assert torch.equal(game.receive(batch, 0, None), torch.zeros(episodes, 2, 1))
    game.step(batch, 0, zeros, sent)
    incoming = game.receive(batch, 1, sent).squeeze(-1).long()
    reward, terminal = game.step(batch, 1, act(state, incoming))
    assert terminal.all()
    return reward


def test_colour_digit_state_oracle_monte_carlo():
    game = make_game("colour-digit")
    reward = colour_digit_return(
        game, 40_000, 22,
        send=lambda s: torch.zeros_like(s["colours"]),
        act=lambda s, _: (s["colours"] + s["digits"].flip(1)) % 2,
    )
    assert set(reward.unique().tolist()) == {2.0, 6.0}  # weight-2 terms always +1
    assert abs(reward.mean().item() - 4.0) < 5 * 2 / sqrt(40_000)


def test_colour_digit_parity_protocol_beats_colour_protocol():
    game = make_game("colour-digit")
    parity = colour_digit_return(
        game, 40_000, 23,
        send=lambda s: s["digits"] % 2,  # "my digit is odd"
        act=lambda s, heard: (s["colours"] + heard) % 2,
    )
    colour = colour_digit_return(
        game, 40_000, 24,
        send=lambda s: s["colours"],  # "my digit is green"
        act=lambda s, heard: (s["digits"] + heard) % 2,
    )
    silent = colour_digit_return(
        game, 40_000, 25,
        send=lambda s: torch.zeros_like(s["colours"]),
        act=lambda s, _: s["colours"],
    )
    se = 4 / sqrt(40_000)  # the per-episode reward's spread is at most 4
    assert abs(parity.mean().item() - 4.0) < 5 * se
    assert abs(colour.mean().item() - 2.0) < 5 * se
    assert abs(silent.mean().item()) < 5 * se


def test_colour_digit_observations():
    game = make_game("colour-digit")
    assert game.obs_kind == "image" and game.obs_shape == (2, 28, 28)
    batch = game.reset(16, gen(26))
    images, labels = game.data.split("train")
    index, colours = batch.state["image_index"], batch.state["colours"]
    assert torch.equal(batch.state["digits"], labels[index])
    for t in range(game.n_steps):
        obs = game.observe(batch, t)
        assert obs.dtype == torch.float32 and obs.shape == (16, 2, 2, 28, 28)
        for b in range(16):
            for a in range(2):
                c = int(colours[b, a])
                digit = images[index[b, a]].float() / 255
                assert digit.max() > 0
                assert torch.equal(obs[b, a, c], digit)
                assert not obs[b, a, 1 - c].any()


def test_colour_digit_symbols_are_the_digit_and_colour_one_hot():
    pixels, symbols = make_game("colour-digit"), make_game("colour-digit", observation="symbols")
    assert symbols.obs_kind == "vector" and symbols.obs_shape == (12,)
    assert pixels.obs_kind == "image"  # the option changes its own instance only
    batch, same = symbols.reset(16, gen(26)), pixels.reset(16, gen(26))
    assert torch.equal(batch.state["digits"], same.state["digits"])  # the same episodes
    for t in range(symbols.n_steps):
        obs = symbols.observe(batch, t)
        assert obs.dtype == torch.float32 and obs.shape == (16, 2, 12)
        for b in range(16):
            for a in range(2):
                want = torch.zeros(12)
                want[int(batch.state["digits"][b, a])] = 1
                want[10 + int(batch.state["colours"][b, a])] = 1
                assert torch.equal(obs[b, a], want)
    with pytest.raises(ProtocolscopeError, match="observation must be 'pixels' or 'symbols'"):
        make_game("colour-digit", observation="digits")


@pytest.mark.parametrize("bits", [1, 3])
def test_colour_digit_message_routing(bits):
    game = make_game("colour-digit", message_bits=bits, n_steps=3)
    batch = game.reset(8, gen(27))
    sent = torch.rand(8, 2, bits, generator=gen(28)).requires_grad_()
    assert torch.equal(game.receive(batch, 0, None), torch.zeros(8, 2, bits))
    assert torch.equal(game.receive(batch, 0, sent), torch.zeros(8, 2, bits))
    for t in (1, 2):
        got = game.receive(batch, t, sent)
        assert torch.equal(got[:, 0], sent[:, 1]) and torch.equal(got[:, 1], sent[:, 0])
    sent.grad = None
    game.receive(batch, 1, sent)[:, 0].sum().backward()
    assert sent.grad[:, 1].eq(1).all() and not sent.grad[:, 0].any()


def test_colour_digit_action_mask_and_timing():
    game = make_game("colour-digit", n_steps=3)
    batch = game.reset(10, gen(29))
    for t in range(3):
        mask = game.action_mask(batch, t)
        assert mask.dtype == torch.bool and mask.shape == (10, 2, 2)
        assert mask[..., 0].all()
        assert mask[..., 1].all() == (t == 2) and mask[..., 1].any() == (t == 2)
        reward, terminal = game.step(batch, t, sample_legal(mask, gen(t)))
        assert terminal.all() == (t == 2) and terminal.any() == (t == 2)
        if t < 2:
            assert not reward.any()
    assert batch.done.all()


# ================================================================== multi-step
def test_multi_step_final_reward():
    game = make_game("multi-step")
    assert (game.n_steps, game.message_bits, game.n_actions) == (5, 1, 10)
    batch = game.reset(400, gen(30))
    other = batch.state["digits"].flip(1)
    right = torch.randint(0, 2, (400, 2), generator=gen(31)).bool()
    final = torch.where(right, other, (other + 1 + torch.randint(0, 9, (400, 2))) % 10)
    for t in range(4):
        # guessing right early earns nothing
        reward, terminal = game.step(batch, t, other)
        assert not reward.any() and not terminal.any()
    reward, terminal = game.step(batch, 4, final)
    assert torch.equal(reward, 0.5 * right.float().sum(dim=1))
    assert set(reward.unique().tolist()) == {0.0, 0.5, 1.0}
    assert terminal.all() and batch.done.all()


def test_multi_step_last_message_is_never_received():
    game = make_game("multi-step", n_steps=4)
    results = []
    for last_message in (0.0, 1.0):
        batch = game.reset(32, gen(32))
        g = gen(33)
        sent, heard, total = None, [], torch.zeros(32)
        for t in range(4):
            heard.append(game.receive(batch, t, sent))
            messages = torch.randint(0, 2, (32, 2, 1), generator=g).float()
            if t == 3:
                messages = torch.full((32, 2, 1), last_message)
            elif sent is not None:
                assert torch.equal(heard[-1], sent.flip(1))  # what was sent at t-1, swapped
            reward, _ = game.step(batch, t, batch.state["digits"].flip(1), messages)
            total += reward
            sent = messages
        results.append((torch.stack(heard), total))
    (heard0, total0), (heard1, total1) = results
    assert torch.equal(heard0, heard1) and torch.equal(total0, total1)
    assert not heard0[0].any()


def test_multi_step_oracle_state_policy():
    game = make_game("multi-step")
    assert game.oracle_reward() == 1.0
    batch = game.reset(500, gen(34))
    for t in range(game.n_steps):
        reward, _ = game.step(batch, t, batch.state["digits"].flip(1))
    assert reward.eq(1.0).all()


@pytest.mark.parametrize(("n_steps", "bits"), [(5, 1), (2, 4), (3, 2)])
def test_multi_step_binary_protocol_reaches_oracle(n_steps, bits):
    """Spell the digit in binary over the T-1 received messages, then decode it."""
    game = make_game("multi-step", n_steps=n_steps, message_bits=bits)
    assert game.config()["n_steps"] == n_steps and game.config()["message_bits"] == bits
    batch = game.reset(300, gen(35))
    digits = batch.state["digits"]
    code = torch.stack([(digits >> i) & 1 for i in range(4)], dim=-1).float()  # (B, 2, 4)
    sent, decoded = None, torch.zeros(300, 2, dtype=torch.long)
    for t in range(n_steps):
        incoming = game.receive(batch, t, sent)
        assert incoming.shape == (300, 2, bits)
        for j in range(bits):
            i = (t - 1) * bits + j  # the bit heard now
            if 0 <= i < 4:
                decoded += incoming[..., j].long() << i
        messages = torch.zeros(300, 2, bits)
        for j in range(bits):
            i = t * bits + j
            if i < 4:
                messages[..., j] = code[..., i]
        assert game.action_mask(batch, t).all()
        reward, _ = game.step(batch, t, decoded, messages)
        sent = messages
    assert torch.equal(decoded, digits.flip(1))
    assert reward.eq(1.0).all()
    assert batch.state["messages"].shape == (300, n_steps, 2, bits)


def test_multi_step_observations_are_grey_digits():
    game = make_game("multi-step")
    batch = game.reset(6, gen(36))
    images, _ = game.data.split("train")
    obs = game.observe(batch, 0)
    assert obs.shape == (6, 2, 1, 28, 28) and game.obs_shape == (1, 28, 28)
    assert torch.equal(obs[:, :, 0], images[batch.state["image_index"]].float() / 255)


# ====================================================================== parity
def parity_batch(bits: list[list[int]]):
    game = make_game("parity")
    batch = game.reset(len(bits), gen())
    batch.state["bits"] = torch.tensor(bits)
    return game, batch


def test_parity_reward_table():
    combos = list(itertools.product((0, 1), repeat=3))  # s1 s2 u2
    game, batch = parity_batch([[s1, s2] for s1, s2, _ in combos])
    actions = torch.tensor([[0, u2] for _, _, u2 in combos])
    reward, terminal = game.step(batch, 0, torch.zeros(8, 2, dtype=torch.long))
    assert not reward.any() and not terminal.any()
    reward, terminal = game.step(batch, 1, actions)
    assert reward.tolist() == [float(sign(s1 + s2 + u2)) for s1, s2, u2 in combos]
    assert terminal.all()


def test_parity_observations_and_routing():
    game = make_game("parity")
    batch = game.reset(20, gen(40))
    assert torch.equal(game.observe(batch, 0), batch.state["bits"])
    assert torch.equal(game.observe(batch, 1), batch.state["bits"])
    sent = torch.rand(20, 2, 1, generator=gen(41)).requires_grad_()
    assert torch.equal(game.receive(batch, 0, None), torch.zeros(20, 2, 1))
    assert torch.equal(game.receive(batch, 0, sent), torch.zeros(20, 2, 1))
    got = game.receive(batch, 1, sent)
    assert not got[:, 0].any()  # agent 1 hears nothing
    assert torch.equal(got[:, 1], sent[:, 0])  # agent 2 hears agent 1
    got.sum().backward()
    assert sent.grad[:, 0].eq(1).all() and not sent.grad[:, 1].any()


def test_parity_action_mask():
    game = make_game("parity")
    batch = game.reset(5, gen(42))
    m0, m1 = game.action_mask(batch, 0), game.action_mask(batch, 1)
    assert m0.shape == m1.shape == (5, 2, 2) and m0.dtype == torch.bool
    assert m0[..., 0].all() and not m0[..., 1].any()
    assert m1[..., 0].all() and not m1[:, 0, 1].any() and m1[:, 1, 1].all()


def test_parity_oracle_protocol():
    game = make_game("parity")
    assert game.oracle_reward() == 1.0
    batch = game.reset(1000, gen(43))
    s = batch.state["bits"]
    sent = s.float().unsqueeze(-1)  # agent 1 tells s1 (agent 2's message is ignored)
    game.step(batch, 0, torch.zeros(1000, 2, dtype=torch.long), sent)
    heard = game.receive(batch, 1, sent)[:, 1, 0].long()
    actions = torch.stack([torch.zeros(1000, dtype=torch.long), heard ^ s[:, 1]], dim=1)
    reward, _ = game.step(batch, 1, actions)
    assert reward.eq(1.0).all()


def test_parity_without_communication_gets_zero():
    states = [[s1, s2] for s1, s2 in itertools.product((0, 1), repeat=2)]
    # every deterministic policy u2 = f(s2); stochastic ones are mixtures of these
    for f in itertools.product((0, 1), repeat=2):
        game, batch = parity_batch(states)
        game.step(batch, 0, torch.zeros(4, 2, dtype=torch.long))
        actions = torch.tensor([[0, f[s2]] for _, s2 in states])
        reward, _ = game.step(batch, 1, actions)
        assert reward.sum().item() == 0.0


# ================================================================= every game
SMALL = {"switch": {}, "colour-digit": {}, "multi-step": {"n_steps": 3}, "parity": {},
         "lewis": {}}


@pytest.mark.parametrize("name", ALL_GAMES)
def test_determinism(name):
    game = make_game(name, **SMALL[name])

    def run(seed):
        batch = game.reset(32, gen(seed))
        obs = [game.observe(batch, t) for t in range(game.n_steps)]
        return batch.state, obs

    state_a, obs_a = run(7)
    state_b, obs_b = run(7)
    state_c, obs_c = run(8)
    assert state_a.keys() == state_b.keys()
    for key in state_a:
        assert torch.equal(state_a[key], state_b[key]), key
    assert all(torch.equal(x, y) for x, y in zip(obs_a, obs_b, strict=True))
    assert any(not torch.equal(state_a[k], state_c[k]) for k in state_a)
    assert any(not torch.equal(x, y) for x, y in zip(obs_a, obs_c, strict=True))


@pytest.mark.parametrize("name", ALL_GAMES)
def test_interface_loop_with_random_legal_actions(name):
    game = make_game(name, **SMALL[name])
    batch_size = 24
    g = gen(50)
    batch = game.reset(batch_size, g)
    ended = torch.zeros(batch_size, dtype=torch.long)
    sent = None
    for t in range(game.n_steps):
        obs = game.observe(batch, t)
        if game.obs_kind == "discrete":
            assert obs.shape == (batch_size, game.n_agents)
            assert obs.min() >= 0 and obs.max() < game.obs_size
        else:
            assert obs.shape == (batch_size, game.n_agents, *game.obs_shape)
            assert obs.min() >= 0 and obs.max() <= 1
        incoming = game.receive(batch, t, sent)
        assert incoming.shape == (batch_size, game.n_agents, game.message_bits)
        mask = game.action_mask(batch, t)
        assert mask.shape == (batch_size, game.n_agents, game.n_actions)
        assert mask.dtype == torch.bool and mask[..., 0].all()
        sent = torch.randint(0, 2, incoming.shape, generator=g).float()
        reward, terminal = game.step(batch, t, sample_legal(mask, g), sent)
        assert reward.shape == (batch_size,) and reward.dtype == torch.float32
        assert terminal.shape == (batch_size,) and terminal.dtype == torch.bool
        ended += terminal.long()
    assert ended.eq(1).all()  # every episode ends exactly once
    assert batch.done.all()


@pytest.mark.parametrize("name", ALL_GAMES)
def test_config_rebuilds_the_game(name):
    game = make_game(name, **SMALL[name])
    again = make_game(name, **game.config())
    assert again.config() == game.config()
    assert (again.n_agents, again.n_steps, again.n_actions, again.message_bits) == (
        game.n_agents, game.n_steps, game.n_actions, game.message_bits)
    assert repr(game).startswith(f"make_game({name!r}")
    assert GAMES[name] is type(game)


def test_registry_lists_every_builtin_game():
    # the MPE games need mpe2 to be built, and are tested in tests/test_mpe*.py
    assert tuple(GAMES) == (*ALL_GAMES, "mpe-speaker-listener", "mpe-reference")


@pytest.mark.parametrize(
    ("name", "options", "message"),
    [
        ("nope", {}, "unknown game 'nope'; choose one of switch, colour-digit, multi-step, parity"),
        ("switch", {"colours": 2}, "game 'switch' has no option 'colours'"),
        ("parity", {"n_steps": 3}, r"game 'parity' has no option 'n_steps' \(options: none\)"),
        ("multi-step", {"n_agents": 3}, "has no option 'n_agents'"),
        ("switch", {"n_agents": 1}, "switch: n_agents must be an integer >= 2, got 1"),
        ("switch", {"n_agents": 2.5}, "switch: n_agents must be an integer >= 2"),
        ("switch", {"n_steps": 0}, "switch: n_steps must be a positive integer, got 0"),
        ("switch", {"n_steps": -3}, "switch: n_steps must be a positive integer, got -3"),
        ("colour-digit", {"n_steps": 1}, "colour-digit: n_steps must be an integer >= 2, got 1"),
        ("colour-digit", {"n_steps": 0}, "colour-digit: n_steps must be an integer >= 2"),
        ("multi-step", {"n_steps": -1}, "multi-step: n_steps must be an integer >= 2, got -1"),
        ("colour-digit", {"message_bits": 0}, r"message_bits must be an integer in 1\.\.16, got 0"),
        ("multi-step", {"message_bits": 17}, r"message_bits must be an integer in 1\.\.16, got 17"),
        ("multi-step", {"message_bits": -2}, r"message_bits must be an integer in 1\.\.16"),
    ],
)
def test_make_game_errors(name, options, message):
    with pytest.raises(ProtocolscopeError, match=message):
        make_game(name, **options)


def test_message_bits_limits_are_inclusive():
    assert make_game("colour-digit", message_bits=16).message_bits == 16
    assert make_game("multi-step", message_bits=1).message_bits == 1


@pytest.mark.parametrize("name", ALL_GAMES)
@pytest.mark.parametrize("size", [0, -4, 2.5, "8"])
def test_bad_batch_size(name, size):
    with pytest.raises(ProtocolscopeError, match="batch size must be a positive integer"):
        make_game(name).reset(size, gen())


@pytest.mark.parametrize("name", ALL_GAMES)
def test_bad_split(name):
    with pytest.raises(ProtocolscopeError, match="split must be 'train' or 'test', got 'valid'"):
        make_game(name).reset(4, gen(), split="valid")
