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
    # the original's RIAL receiver is Linear(one-hot): batch norm and ReLU are DIAL's
    # alone there (comm.lua sets model_comm_narrow = model_dial), so --message-relu
    # does not reach it
    one_hot = method.name == "rial" and config.rial_receiver == "one-hot"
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
        message_relu=config.message_relu and not one_hot,
        input_bn=config.input_bn,
        bn_eval=config.bn_eval,
        bn_gamma_init=config.bn_gamma_init,
        bn_stats=config.bn_stats,
        receiver_layout=config.receiver_layout,
        message_one_hot=one_hot,
        gru=config.gru,
        listens=method.listens,
        own_message_input=method.own_message_input,
        extra_outputs=algorithm.extra_outputs,
    )
    return CNet(spec)
