"""The plain batched baseline of a training epoch, timed beside the project's own.

    python analysis/bench/bench_plain.py [--agents 3] [--epochs 20] [--rounds 5] [--members 8]
                                   [--profile]

The baseline is what one would write by hand: a 2-layer ``nn.GRU`` stepped one step
at a time, ``nn.Embedding`` lookups for the observation, the previous action and the
agent index, batch norm and a linear layer on the incoming message, an MLP head; the
target network runs alongside without gradients; the DRU adds noise and a logistic;
the TD loss over (t, b, a) is backpropagated through the channel (DIAL) and one
RMSprop step is taken.  Same B, T, sizes and episodes (the project's Switch game) as
``Learner.train_epoch``.  All are timed in this process, one thread, in alternating
rounds, and the median over rounds of each round's ratio is printed, with the
population (``--members`` runs in one process) beside them; ``--profile`` prints
``torch.profiler``'s table of the baseline and of the project's epoch instead.  Run
it on a quiet machine: name the CPU (``lscpu``) beside any figure it prints.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys

import torch
from torch import nn

from protocolscope.algorithms.base import epsilon_greedy
from protocolscope.config import TrainConfig
from protocolscope.model.dru import DRU
from protocolscope.training.bench import alternating_medians
from protocolscope.training.learner import Learner


class PlainCNet(nn.Module):
    """The C-Net written plainly (shared parameters, discrete observations)."""

    def __init__(self, n_obs: int, n_actions: int, n_agents: int, bits: int, hidden: int):
        super().__init__()
        self.obs = nn.Embedding(n_obs, hidden)
        self.action = nn.Embedding(n_actions + 1, hidden)
        self.agent = nn.Embedding(n_agents, hidden)
        self.msg_bn = nn.BatchNorm1d(bits)
        self.msg = nn.Linear(bits, hidden)
        self.rnn = nn.GRU(hidden, hidden, num_layers=2)
        self.head = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(),
                                  nn.Linear(hidden, n_actions + bits))
        self.n_actions = n_actions

    def forward(self, obs, incoming, prev_action, agents, h):
        b, n = obs.shape
        z = self.obs(obs) + self.action(prev_action) + self.agent(agents)
        z = z + self.msg(self.msg_bn(incoming.reshape(b * n, -1))).view(b, n, -1)
        out, h = self.rnn(z.reshape(1, b * n, -1), h)
        y = self.head(out[0]).view(b, n, -1)
        return y[..., : self.n_actions], y[..., self.n_actions:], h


class PlainLearner:
    """One DIAL epoch with :class:`PlainCNet`: the baseline of docs/performance.md."""

    def __init__(self, config: TrainConfig) -> None:
        self.config = config
        self.game = game = config.make_game()
        self.net = PlainCNet(game.obs_size, game.n_actions, game.n_agents, game.message_bits,
                             config.hidden)
        self.target = PlainCNet(game.obs_size, game.n_actions, game.n_agents,
                                game.message_bits, config.hidden)
        self.target.load_state_dict(self.net.state_dict())
        self.target.requires_grad_(False)
        self.dru = DRU(config.sigma)
        self.optimizer = torch.optim.RMSprop(self.net.parameters(), lr=config.lr, alpha=0.99,
                                             eps=1e-8)

    def train_epoch(self, gen: torch.Generator) -> torch.Tensor:
        cfg, game = self.config, self.game
        b, n = cfg.batch_size, game.n_agents
        batch = game.reset(b, gen)
        agents = torch.arange(n).expand(b, n)
        prev = torch.full((b, n), game.n_actions, dtype=torch.long)
        h = h_t = None
        sent = None
        qs, q_next, rewards, alive, terminal = [], [], [], [], []
        for t in range(game.n_steps):
            alive.append(~batch.done)
            obs = game.observe(batch, t)
            incoming = game.receive(batch, t, sent)
            mask = game.action_mask(batch, t)
            q, m, h = self.net(obs, incoming, prev, agents, h)
            with torch.no_grad():
                q_tgt, _, h_t = self.target(obs, incoming.detach(), prev, agents, h_t)
                q_next.append(q_tgt.masked_fill(~mask, float("-inf")).amax(-1))
            actions = epsilon_greedy(q.detach(), mask, cfg.epsilon, gen)
            sent = self.dru(m, training=True, generator=gen)
            r, term = game.step(batch, t, actions, (m.detach() > 0).float())
            qs.append(q.gather(-1, actions.unsqueeze(-1)).squeeze(-1))
            rewards.append(r)
            terminal.append(term)
            prev = actions
        q_taken, target_max = torch.stack(qs), torch.stack(q_next)
        bootstrap = torch.zeros_like(target_max)
        bootstrap[:-1] = target_max[1:]
        not_term = (~torch.stack(terminal)).unsqueeze(-1)
        y = torch.stack(rewards).unsqueeze(-1) + cfg.gamma * not_term * bootstrap
        loss = (((y - q_taken) * torch.stack(alive).unsqueeze(-1)) ** 2).sum() / (b * n)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.net.parameters(), cfg.grad_clip)
        self.optimizer.step()
        return loss.detach()


def profile_step(name: str, step, epochs: int, rows: int = 15) -> None:
    """``torch.profiler``'s top ops (self CPU time) of ``epochs`` calls of ``step``."""
    from torch.profiler import ProfilerActivity, profile

    for _ in range(3):
        step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(epochs):
            step()
    table = prof.key_averages()
    print(f"== {name}: {sum(e.count for e in table) / epochs:.0f} profiler events per epoch")
    print(table.table(sort_by="self_cpu_time_total", row_limit=rows))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=3)
    parser.add_argument("--epochs", type=int, default=20, help="timed epochs per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--members", type=int, default=8, help="population size (0: none)")
    parser.add_argument("--profile", action="store_true",
                        help="print torch.profiler's top ops of the baseline and of Learner")
    args = parser.parse_args(argv)
    if args.epochs < 1 or args.rounds < 1 or args.agents < 2 or args.members < 0:
        parser.error("--epochs >= 1, --rounds >= 1, --agents >= 2 and --members >= 0")
    torch.set_num_threads(1)
    config = TrainConfig(game="switch", n_agents=args.agents)
    torch.manual_seed(0)
    plain = PlainLearner(config)
    ours = Learner(config, config.make_game())
    g_plain, g_ours = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    steps = {"plain": lambda: float(plain.train_epoch(g_plain)),
             "ours": lambda: float(ours.train_epoch(g_ours)[0])}
    if args.members:
        configs = [dataclasses.replace(config, seed=k) for k in range(args.members)]
        pop = Learner(configs, config.make_game())
        gens = [torch.Generator().manual_seed(k) for k in range(args.members)]
        steps["population"] = lambda: float(pop.train_epoch(gens)[0][0])
    if args.profile:
        for name in ("plain", "ours"):
            profile_step(name, steps[name], args.epochs)
        return 0
    times = alternating_medians(steps, args.rounds, args.epochs)

    def ratio(num: str, den: str, scale: float = 1.0) -> str:
        ratios = [scale * a / b for a, b in zip(times[num], times[den], strict=True)]
        return (f"median {statistics.median(ratios):.2f}x (rounds: "
                + " ".join(f"{r:.2f}" for r in ratios) + ")")

    print(f"switch n={args.agents} DIAL, B={config.batch_size}, one thread, {args.rounds} "
          f"alternating rounds of {args.epochs} epochs (ratios only: name the CPU beside them)")
    print(f"  protocolscope Learner against the plain nn.GRU baseline: "
          f"{ratio('plain', 'ours')} the baseline's speed")
    if args.members:
        print(f"  population of {args.members} against {args.members} single runs: "
              f"{ratio('ours', 'population', args.members)} the throughput")
        print(f"  population of {args.members} against {args.members} baseline runs: "
              f"{ratio('plain', 'population', args.members)} the throughput")
    return 0


if __name__ == "__main__":
    sys.exit(main())
