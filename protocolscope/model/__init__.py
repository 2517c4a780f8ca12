"""The model: the C-Net (:mod:`.cnet`), the DRU channel unit (:mod:`.dru`), the C-Net a
configuration needs (:mod:`.network`), the paper's C-Net written out as a reference that the
fast one equals (:mod:`.cnet_reference`) and where tensors live (:mod:`.device`).

The model knows no game, algorithm or training loop: its inputs are tensors and a
:class:`~protocolscope.model.cnet.CNetSpec`.
"""
