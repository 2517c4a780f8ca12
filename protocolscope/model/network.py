"""The C-Net that a training configuration needs for a game.

The model reads the configuration and the game through their attributes alone (no import
of either): ``config.channel(bits)`` and ``config.algorithm_class`` say what the
algorithm's C-Net must have (its message head's width, whether it listens, a value head).
"""

from __future__ import annotations

from typing import Any

from protocolscope.model.cnet import CNet, CNetSpec


def build_network(config: Any, game: Any) -> CNet:
    """The C-Net that ``config.method`` needs for ``game`` (a
    :class:`~protocolscope.config.TrainConfig` and a :class:`~protocolscope.games.Game`);
    weights from torch's global RNG."""
    channel = config.channel(game.message_bits)
    # the original's RIAL receiver is Linear(one-hot): batch norm and ReLU are DIAL's
    # alone there (comm.lua sets model_comm_narrow = model_dial), so --message-relu
    # does not reach it
    one_hot = channel.name == "rial" and config.rial_receiver == "one-hot"
    spec = CNetSpec(
        n_agents=game.n_agents,
        n_actions=game.n_actions,
        message_bits=game.message_bits,
        message_outputs=channel.message_outputs,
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
        listens=channel.listens,
        own_message_input=channel.own_message_input,
        extra_outputs=config.algorithm_class.extra_outputs_of(config),
        central_critic=getattr(config, "critic", "local") == "central",
    )
    return CNet(spec)
