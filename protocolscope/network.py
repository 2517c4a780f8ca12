"""The C-Net that a training configuration needs for a game."""

from __future__ import annotations

from protocolscope.algorithms import algorithm_class
from protocolscope.cnet import CNet, CNetSpec
from protocolscope.config import TrainConfig
from protocolscope.games.base import Game


def build_network(config: TrainConfig, game: Game) -> CNet:
    """The C-Net that ``config.method`` needs for ``game``; weights from torch's global RNG."""
    algorithm = algorithm_class(config.method)
    method = algorithm.channel(game.message_bits, config)
    spec = CNetSpec(
        n_agents=game.n_agents,
        n_actions=game.n_actions,
        message_bits=game.message_bits,
        message_outputs=method.message_outputs,
        obs_kind=game.obs_kind,
        obs_size=game.obs_size,
        obs_shape=tuple(game.obs_shape),
        hidden=config.hidden,
        n_steps=game.n_steps,
        share_parameters=config.share_parameters,
        identical_init=config.ns_init == "copy",
        message_relu=config.message_relu,
        input_bn=config.input_bn,
        bn_eval=config.bn_eval,
        listens=method.listens,
        own_message_input=method.own_message_input,
        extra_outputs=algorithm.extra_outputs,
    )
    return CNet(spec)
