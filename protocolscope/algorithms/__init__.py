"""The learning algorithms, one file each (docs/learners.md, "Algorithms").

=========  ==========================================  ===============================
name       file                                        channel
=========  ==========================================  ===============================
dial       :mod:`~protocolscope.algorithms.dial`       DRU, the gradient crosses
rial       :mod:`~protocolscope.algorithms.rial`       a word chosen from Q-values
nocomm     :mod:`~protocolscope.algorithms.nocomm`     silent
pg         :mod:`~protocolscope.algorithms.pg`         a word sampled from a policy
gumbel     :mod:`~protocolscope.algorithms.gumbel`     straight-through Gumbel-softmax
ppo        :mod:`~protocolscope.algorithms.ppo`        DRU, the gradient crosses
ppo-words  :mod:`~protocolscope.algorithms.ppo`        a word sampled as an action
ppo-nocomm :mod:`~protocolscope.algorithms.ppo`        silent
=========  ==========================================  ===============================

What they share: :mod:`~protocolscope.algorithms.rollout` (the engine that plays a batch
of episodes), :mod:`~protocolscope.algorithms.base` (the interface) and
:mod:`~protocolscope.algorithms.qlearning` (TD target and target network).  Each
algorithm's :meth:`~protocolscope.algorithms.base.Algorithm.epoch_loss` reads top to
bottom in its file; :mod:`~protocolscope.algorithms.dial_textbook` is DIAL in one file,
as the paper writes it.
"""

from __future__ import annotations

from protocolscope.algorithms.base import (
    Algorithm,
    Channel,
    Sent,
    epsilon_greedy,
    index_to_bits,
)
from protocolscope.algorithms.dial import DIAL, DRUChannel
from protocolscope.algorithms.gumbel import Gumbel, GumbelChannel
from protocolscope.algorithms.nocomm import NoComm, SilentChannel
from protocolscope.algorithms.pg import PolicyGradient, PolicyWordChannel
from protocolscope.algorithms.ppo import PPO, PPONoComm, PPOWords
from protocolscope.algorithms.rial import RIAL, QWordChannel
from protocolscope.algorithms.rollout import Trace, greedy_action, rollout
from protocolscope.errors import require

#: name -> algorithm class (the CLI's ``--method`` choices, in this order)
ALGORITHMS: dict[str, type[Algorithm]] = {
    cls.name: cls for cls in (DIAL, RIAL, NoComm, PolicyGradient, Gumbel, PPO, PPOWords,
                              PPONoComm)}
METHODS = tuple(ALGORITHMS)


def algorithm_class(name: str) -> type[Algorithm]:
    """The :class:`Algorithm` called ``name``."""
    require(name in ALGORITHMS,
            f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
    return ALGORITHMS[name]


def get_channel(name: str, message_bits: int) -> Channel:
    """The channel of algorithm ``name`` for messages of ``message_bits`` digits (its
    training options at their defaults: what execution and analysis need)."""
    return algorithm_class(name).channel(message_bits)


__all__ = ["ALGORITHMS", "METHODS", "Algorithm", "Channel", "DIAL", "DRUChannel", "Gumbel",
           "GumbelChannel", "NoComm", "PPO", "PPONoComm", "PPOWords", "PolicyGradient",
           "PolicyWordChannel", "QWordChannel",
           "RIAL", "Sent", "SilentChannel", "Trace", "algorithm_class", "epsilon_greedy",
           "get_channel", "greedy_action", "index_to_bits", "rollout"]
