"""DIAL in one file: the switch riddle learned by differentiable inter-agent learning.

Foerster, Assael, de Freitas and Whiteson (2016), "Learning to Communicate with Deep
Multi-Agent Reinforcement Learning", section 5.2 and Algorithm 1 (appendix A), written
top to bottom in the manner of CleanRL: the C-Net, the DRU, the rollout of a batch of
episodes, the TD target with a target network, the loss whose gradient crosses the
channel, and the update.  It imports torch and the game, nothing else.

It is protocolscope's DIAL at its defaults (``TrainConfig(game="switch", method="dial")``)
written plainly, for reading: the fast path folds and batches the same computation
(protocolscope.model.cnet, protocolscope.algorithms.rollout).  The same seed gives the same
weights, episodes, exploration and channel noise, so the same losses:
tests/test_dial_textbook.py holds them equal within 1e-6 over 50 epochs.  That needs the
random numbers drawn where, and in the order, the fast path draws them:

* the initial weights from torch's global RNG after ``torch.manual_seed(seed)``, tensor by
  tensor in the C-Net's order: lookup table, MsgNet, GRU 1, GRU 2, output MLP;
* everything else from one ``torch.Generator`` seeded with ``seed``: each epoch the game's
  reset (who is in the room each day), then at every step the exploration's two draws
  (a random legal action, then the coin of epsilon) and then the DRU's noise.

Shapes: B episodes, n agents, T steps, H hidden units; the C-Net runs on R = B * n rows,
row ``b * n + a`` being agent a of episode b (parameter sharing: one network, the agent
index an input).  ``python -m protocolscope.algorithms.dial_textbook`` trains it.
"""

from __future__ import annotations

import torch

from protocolscope.games.switch import Switch

N_ACTIONS, OBS_SIZE, BITS = Switch.n_actions, Switch.obs_size, Switch.message_bits
NO_ACTION = N_ACTIONS  # the previous-action input of the first step: "no action yet"

# ------------------------------------------------------------------ the C-Net (6.1)


def init_cnet(n_agents: int, hidden: int = 128) -> dict[str, torch.Tensor]:
    """theta, the C-Net's weights, drawn from torch's global RNG in the C-Net's order."""

    def uniform(*shape: int, fan_in: int) -> torch.Tensor:  # U(-1/sqrt(fan_in), +...)
        bound = 1.0 / fan_in**0.5
        return torch.empty(shape).uniform_(-bound, bound)

    h = hidden
    vocab = OBS_SIZE + (N_ACTIONS + 1) + n_agents  # one table: o, u_{t-1}, a
    theta = {"lookup": torch.randn(vocab, h),
             "bn.weight": torch.ones(BITS), "bn.bias": torch.zeros(BITS),
             "msg.weight": uniform(BITS, h, fan_in=BITS), "msg.bias": uniform(h, fan_in=BITS)}
    for gru in ("gru1", "gru2"):
        theta[gru + ".w_ih"] = uniform(h, 3 * h, fan_in=h)
        theta[gru + ".w_hh"] = uniform(h, 3 * h, fan_in=h)
        theta[gru + ".b_ih"] = uniform(3 * h, fan_in=h)
        theta[gru + ".b_hh"] = uniform(3 * h, fan_in=h)
    for layer, width in (("out1", h), ("out2", N_ACTIONS + BITS)):  # |U| + |M| outputs
        theta[layer + ".weight"] = uniform(h, width, fan_in=h)
        theta[layer + ".bias"] = uniform(width, fan_in=h)
    return {name: p.requires_grad_() for name, p in theta.items()}


def batch_norm(theta, x, t, running, training):
    """BatchNorm of the (R, bits) incoming messages, with running statistics per step t
    (what an agent hears depends on the day): x_hat = (x - mean) / sqrt(var + 1e-5)."""
    if training:
        mean, var = x.mean(0), x.var(0, unbiased=False)  # this batch's statistics
        if running is not None:  # for execution: mu_t <- 0.9 mu_t + 0.1 mean, the same for var
            with torch.no_grad():
                rows = x.shape[0]
                running["mean"][t] = 0.9 * running["mean"][t] + 0.1 * mean
                running["var"][t] = 0.9 * running["var"][t] + 0.1 * var * rows / (rows - 1)
    else:
        mean, var = running["mean"][t], running["var"][t]
    return (x - mean) / torch.sqrt(var + 1e-5) * theta["bn.weight"] + theta["bn.bias"]


def gru(theta, layer, x, h):
    """A GRU cell:  r = sigmoid(W_ir x + W_hr h + b_r),  z = sigmoid(W_iz x + W_hz h + b_z),
    n = tanh(W_in x + b_in + r * (W_hn h + b_hn)),  h' = (1 - z) * n + z * h."""
    i_r, i_z, i_n = (x @ theta[layer + ".w_ih"] + theta[layer + ".b_ih"]).chunk(3, dim=-1)
    h_r, h_z, h_n = (h @ theta[layer + ".w_hh"] + theta[layer + ".b_hh"]).chunk(3, dim=-1)
    r, z = torch.sigmoid(i_r + h_r), torch.sigmoid(i_z + h_z)
    n = torch.tanh(i_n + r * h_n)
    return (1 - z) * n + z * h


def cnet(theta, obs, incoming, prev_action, h, t, running=None, training=True):
    """One step of every agent of every episode:  Q(.), m^a_t = C-Net(o^a_t, m^a'_{t-1},
    h^a_{t-1}, u^a_{t-1}, a; theta), as section 6.1 builds it:

        z^a_t  = Lookup(o) + Lookup(u_{t-1}) + Lookup(a) + MsgNet(m^a'_{t-1}),
                 MsgNet(m) = Linear(BatchNorm(m))
        h1 = GRU(z, h1),  h2 = GRU(h1, h2)
        Q(o, u) for every u, m^a_t = MLP[H, H, |U| + |M|](h2)
    """
    b, n = obs.shape
    agent = torch.arange(n).expand(b, n)
    index = torch.stack([obs, OBS_SIZE + prev_action, OBS_SIZE + N_ACTIONS + 1 + agent], -1)
    z = theta["lookup"][index.view(b * n, 3)].sum(1)  # (R, H): the three lookups
    x = batch_norm(theta, incoming.reshape(b * n, BITS), t, running, training)
    z = z + x @ theta["msg.weight"] + theta["msg.bias"]
    h1 = gru(theta, "gru1", z, h[0])
    h2 = gru(theta, "gru2", h1, h[1])
    out = torch.relu(h2 @ theta["out1.weight"] + theta["out1.bias"])
    out = (out @ theta["out2.weight"] + theta["out2.bias"]).view(b, n, -1)
    return out[..., :N_ACTIONS], out[..., N_ACTIONS:], (h1, h2)


# --------------------------------------------------------- acting and the channel


def epsilon_greedy(q, mask, epsilon, generator):
    """u^a_t: with probability epsilon a uniformly random legal action, else
    argmax_u Q(o^a_t, ..., u).  Two draws per step: the random action, then the coin."""
    greedy = q.masked_fill(~mask, float("-inf")).argmax(-1)
    if epsilon <= 0:
        return greedy
    random = torch.rand(mask.shape, generator=generator).masked_fill(~mask, -1.0).argmax(-1)
    explore = torch.rand(greedy.shape, generator=generator) < epsilon
    return torch.where(explore, random, greedy)


def dru(m, sigma, generator, training):
    """The discretise/regularise unit (section 5.2):

        training:   m_hat = DRU(m) = Logistic(m + N(0, sigma^2))   real, differentiable
        execution:  m_hat = DRU(m) = 1{m > 0}                      one bit per message
    """
    if not training:
        return (m > 0).to(m.dtype)
    return torch.sigmoid(m + sigma * torch.randn(m.shape, generator=generator))


# ------------------------------------------------------------------- the rollout


def rollout(theta, theta_target, game, batch_size, generator, epsilon, sigma, running,
            training=True):
    """Play B episodes, all agents of all episodes in one C-Net call per step.  In
    training the target network steps beside the online one (same inputs, no gradient),
    giving max_u Q^-(o_t, u) for the TD target; the online messages keep their graph."""
    batch = game.reset(batch_size, generator)  # draw: who is in the room each day
    rows, hidden = batch_size * game.n_agents, theta["lookup"].shape[1]
    h = h_target = (torch.zeros(rows, hidden), torch.zeros(rows, hidden))  # h^a_0 = 0
    prev_action = torch.full((batch_size, game.n_agents), NO_ACTION)
    sent = None  # m_hat_{t-1}, the DRU's output of yesterday
    steps = {k: [] for k in ("reward", "alive", "terminal", "q_taken", "target_max")}
    for t in range(game.n_steps):
        obs = game.observe(batch, t)  # (B, n): 1 for the agent in the room
        steps["alive"].append(~batch.done)  # the episode had not ended before day t
        # the bulb: today's visitor hears what yesterday's visitor sent.  Linear in sent
        # and no detach, so dL/dm_hat reaches the sender: DIAL's gradient across agents.
        incoming = game.receive(batch, t, sent)
        mask = game.action_mask(batch, t)  # only the agent in the room may Tell
        q, m, h = cnet(theta, obs, incoming, prev_action, h, t, running, training)
        if training:
            with torch.no_grad():
                q_target, _, h_target = cnet(theta_target, obs, incoming.detach(), prev_action,
                                             h_target, t)
            steps["target_max"].append(q_target.masked_fill(~mask, float("-inf")).amax(-1))
        actions = epsilon_greedy(q.detach(), mask, epsilon if training else 0.0, generator)
        sent = dru(m, sigma, generator, training)  # draw: the channel noise
        reward, terminal = game.step(batch, t, actions)
        steps["reward"].append(reward)
        steps["terminal"].append(terminal)
        steps["q_taken"].append(q.gather(-1, actions.unsqueeze(-1)).squeeze(-1))
        prev_action = actions
    return {k: torch.stack(v) for k, v in steps.items() if v}  # each (T, B[, n])


# ------------------------------------------------------------------- the DIAL loss


def td_loss(trace, gamma):
    """The DQN loss of every agent and step, averaged over the B * n agents of the batch:

        y^a_t = r_t                                     if s_t is terminal (or t = T)
        y^a_t = r_t + gamma * max_u Q^-(o^a_{t+1}, ..., u)   otherwise
        L     = sum_{t, b, a} alive_t * (y^a_t - Q(o^a_t, ..., u^a_t))^2 / (B n)

    y carries no gradient (theta^-).  The messages have no loss of their own: the
    receivers' errors flow back through m_hat = DRU(m) into the senders, Algorithm 1's

        mu^a_t = sum_a' d (Delta Q^a'_{t+1})^2 / d m_hat^a_t
                 + mu^a'_{t+1} d m_hat^a'_{t+1} / d m_hat^a_t
        grad theta += mu^a_t  d DRU(m^a_t) / d m^a_t  d m^a_t / d theta

    which autograd computes from the rollout's graph (the messages were never detached).
    """
    q_taken, target_max = trace["q_taken"], trace["target_max"]  # (T, B, n)
    bootstrap = torch.cat([target_max[1:], torch.zeros_like(target_max[:1])])  # Q^- at t+1
    not_terminal = (~trace["terminal"]).unsqueeze(-1)
    y = trace["reward"].unsqueeze(-1) + gamma * not_terminal * bootstrap
    delta = (y - q_taken) * trace["alive"].unsqueeze(-1)
    rows = q_taken.shape[1] * q_taken.shape[2]
    return delta.pow(2).sum() / rows


# ------------------------------------------------------------------------ training


def train(epochs=5000, seed=0, n_agents=3, batch_size=32, hidden=128, lr=5e-4,
          rms_alpha=0.99, rms_eps=1e-8, grad_clip=10.0, gamma=1.0, epsilon=0.05,
          sigma=2.0, target_update=100, log_every=0):
    """Train DIAL on the switch riddle; returns (each epoch's loss, theta, running stats).
    One epoch: one batch of B episodes, its loss, one step of torch's RMSprop (the fast
    path's default; the paper's "RMSProp with momentum 0.95" is its preset "paper")."""
    game = Switch(n_agents)
    torch.manual_seed(seed)
    theta = init_cnet(n_agents, hidden)
    theta_target = {k: p.detach().clone() for k, p in theta.items()}  # theta^- = theta
    running = {"mean": torch.zeros(game.n_steps, BITS), "var": torch.ones(game.n_steps, BITS)}
    params = list(theta.values())
    optimizer = torch.optim.RMSprop(params, lr=lr, alpha=rms_alpha, eps=rms_eps)
    generator = torch.Generator().manual_seed(seed)
    losses = []
    for epoch in range(epochs):
        if epoch > 0 and epoch % target_update == 0:  # every C epochs: theta^- <- theta
            theta_target = {k: p.detach().clone() for k, p in theta.items()}
        trace = rollout(theta, theta_target, game, batch_size, generator, epsilon, sigma,
                        running)
        loss = td_loss(trace, gamma)
        optimizer.zero_grad()
        loss.backward()  # the TD errors, through the channel into the senders
        torch.nn.utils.clip_grad_norm_(params, grad_clip)  # g <- g * min(1, 10 / |g|)
        optimizer.step()  # v <- a v + (1 - a) g^2;  theta <- theta - lr g / (sqrt(v) + eps)
        losses.append(loss.item())
        if log_every and (epoch + 1) % log_every == 0:
            reward = evaluate(theta, running, game, 1000, seed + 1_000_003)  # test episodes
            print(f"epoch {epoch + 1}: loss {loss.item():.4f}, test reward {reward:.3f} "
                  f"(oracle {game.oracle_reward():.3f})")
    return losses, theta, running


@torch.no_grad()
def evaluate(theta, running, game, episodes, seed):
    """Mean reward of decentralised execution: greedy actions, the discretised channel
    1{m > 0}, batch norm on the running statistics."""
    generator = torch.Generator().manual_seed(seed)
    trace = rollout(theta, None, game, episodes, generator, 0.0, 0.0, running, training=False)
    return trace["reward"].sum(0).mean().item()


if __name__ == "__main__":
    train(log_every=100)
