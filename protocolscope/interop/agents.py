"""Decentralised execution: each agent of a checkpoint acting alone.

Training is centralised (one batched C-Net call for all agents, gradients through
the channel for DIAL); execution need not be.  An :class:`AgentPolicy` holds one
agent's own recurrent state, previous action and (RIAL) previous message, sees only
its own observation dict from :mod:`protocolscope.interop.pettingzoo_env` (private
observation, the discrete bits it receives, its legal actions, the step) and
returns ``{"action": int, "message": bits}``.  It runs the checkpoint's C-Net on a
batch of one agent row (:meth:`CNet.for_agent` and ``forward(agents=)``); batch
norm is in eval mode, so that row computes what it computes inside the batched
evaluator, and play is greedy exactly as in :func:`protocolscope.algorithms.rollout.rollout`
with ``epsilon=0`` and the discrete channel (:meth:`protocolscope.algorithms.Channel.greedy`).

:func:`play_decentralised` drives the PettingZoo environment with these agents
(tests/test_pettingzoo.py checks it step by step against the batched rollout).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from protocolscope.algorithms import get_channel, greedy_action
from protocolscope.errors import require
from protocolscope.model.cnet import CNet

if TYPE_CHECKING:
    from protocolscope.runs.checkpoint import Checkpoint


class AgentPolicy:
    """Agent ``agent`` of a trained C-Net, with its own memory; call :meth:`act` per step.

    Building one puts ``net`` in eval mode (as evaluation does).

    ``q_values`` holds the environment Q-values of the last step (numpy, |U|) for
    inspection.  :meth:`reset` starts a new episode.
    """

    def __init__(self, net: CNet, agent: int, method: str, threshold: float = 0.0) -> None:
        self.method = get_channel(method, net.spec.message_bits)
        require(net.spec.bn_eval == "running",
                "bn_eval='batch' normalises each agent by the other episodes of its batch; "
                "a decentralised agent alone needs a network with bn_eval='running'")
        self.agent = agent
        self.name = f"agent_{agent}"
        self.threshold = float(threshold)
        self.net = net.eval().for_agent(agent)  # eval: batch norm on running statistics
        self.spec = net.spec
        self._column = torch.tensor([[agent]])  # the agent index of the one row (shared mode)
        self.reset()

    def reset(self) -> None:
        """Forget the episode: zero recurrent state, no previous action or message."""
        spec = self.spec
        zeros = torch.zeros(1, 1, spec.hidden)
        self._h = (zeros, zeros)
        self._prev_action = torch.full((1, 1), spec.n_actions, dtype=torch.long)
        self._prev_message = self.method.initial_message_input(1, 1)
        self._task: torch.Tensor | None = None
        self.q_values: np.ndarray | None = None

    def act(self, observation: dict[str, Any]) -> dict[str, Any]:
        """The greedy legal action and the message for one observation dict."""
        spec, net = self.spec, self.net
        require(not net.training, f"{self.name}: the network was put back in training mode; "
                "build the policy again from a network in eval mode")
        step = int(observation["step"])
        if spec.obs_kind == "discrete":
            obs = torch.tensor([[int(observation["observation"])]])
        else:
            image = np.asarray(observation["observation"], dtype=np.float32)
            obs = torch.from_numpy(image).reshape(1, 1, *spec.obs_shape)
        incoming = torch.as_tensor(np.asarray(observation["messages"], dtype=np.float32))
        incoming = incoming.reshape(1, 1, spec.message_bits)
        legal = torch.as_tensor(np.asarray(observation["action_mask"]) != 0)
        legal = legal.reshape(1, 1, spec.n_actions)
        with torch.inference_mode():
            if spec.obs_kind == "image" and self._task is None:
                self._task = net.task_gates(obs)  # constant over the episode, as in rollout
            q, m_out, self._h = net(obs, incoming, self._prev_action, self._h,
                                    self._prev_message, self._task, step=step,
                                    agents=self._column)
            action = greedy_action(q, legal)  # as the play loop chooses
            sent = self.method.greedy(m_out, self.threshold)
        self._prev_action, self._prev_message = action, sent.message_input
        self.q_values = q[0, 0].numpy().copy()
        return {"action": int(action),
                "message": sent.discrete[0, 0].numpy().astype(np.int8)}

    __call__ = act

    def __repr__(self) -> str:
        return f"AgentPolicy({self.name}, method={self.method.name!r})"


def decentralised_agents(checkpoint: Checkpoint) -> list[AgentPolicy]:
    """One :class:`AgentPolicy` per agent of ``checkpoint`` (its network set to eval mode).

    In NS mode (``share_parameters=False``) each policy's network is a view of its
    own group's weights; with shared parameters all use the one network, told
    apart by the agent index input.
    """
    cfg, net = checkpoint.config, checkpoint.net
    return [AgentPolicy(net, a, cfg.method, cfg.threshold)
            for a in range(checkpoint.game.n_agents)]


def play_decentralised(
    checkpoint: Checkpoint, n_episodes: int = 200, seed: int = 0, split: str = "test"
) -> dict[str, Any]:
    """Mean and normalised reward of :func:`decentralised_agents` in the PettingZoo env.

    Episode ``i`` is ``env.reset(seed=seed + i)``: the same episode as
    ``rollout(net, game, 1, torch.Generator().manual_seed(seed + i), split=split)``.
    """
    from protocolscope.interop.pettingzoo_env import ProtocolscopeParallelEnv

    require(isinstance(n_episodes, int) and n_episodes > 0,
            f"episodes must be a positive integer, got {n_episodes!r}")
    env = ProtocolscopeParallelEnv(checkpoint.game, split=split)
    agents = decentralised_agents(checkpoint)
    totals = []
    for i in range(n_episodes):
        observations, _ = env.reset(seed=seed + i)
        for policy in agents:
            policy.reset()
        total = 0.0
        while env.agents:
            actions = {p.name: p.act(observations[p.name]) for p in agents}
            observations, rewards, _, _, _ = env.step(actions)
            total += rewards[agents[0].name]
        totals.append(total)
    mean = float(np.mean(totals))
    oracle = checkpoint.game.oracle_reward()
    return {"mean_reward": mean, "normalised_reward": mean / oracle, "oracle_reward": oracle,
            "episodes": n_episodes, "seed": seed, "split": split}
