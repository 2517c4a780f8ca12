"""Deprecated names, kept for one release: a method's channel is now a
:class:`protocolscope.algorithms.Channel`, defined in its algorithm's file.

``get_method(name, bits)`` is :func:`protocolscope.algorithms.get_channel`; ``DIAL``,
``RIAL`` and ``NoComm`` here are the channel classes ``DRUChannel``, ``QWordChannel``
and ``SilentChannel``.
"""

from __future__ import annotations

from protocolscope.algorithms import (
    METHODS,
    Channel,
    DRUChannel,
    GumbelChannel,
    PolicyWordChannel,
    QWordChannel,
    Sent,
    SilentChannel,
    epsilon_greedy,
    get_channel,
    index_to_bits,
)

Method = Channel
DIAL, RIAL, NoComm = DRUChannel, QWordChannel, SilentChannel
#: name -> channel class
METHOD_CLASSES: dict[str, type[Channel]] = {
    cls.name: cls for cls in (DRUChannel, QWordChannel, SilentChannel, PolicyWordChannel,
                              GumbelChannel)}
get_method = get_channel

__all__ = ["DIAL", "METHODS", "METHOD_CLASSES", "Method", "NoComm", "RIAL", "Sent",
           "epsilon_greedy", "get_method", "index_to_bits"]
