"""Short training runs whose every number must not move when the training code is
restructured (issue 25: "curves bit-identical before and after").

``python tests/golden_curves.py`` writes this machine's entry of
``tests/data/golden_curves.json`` from the current code; the entries were written at
revision fdc7f62, before the algorithm-per-file change, and
``tests/test_golden_curves.py`` holds every later revision to them.  Bit identity holds
on one kind of CPU only (another vector width rounds differently, and a flipped greedy
action changes a curve), so the file keeps one entry per :func:`cpu_key`: the 2-core
AMD EPYC (AVX2 and AVX-512) and Intel Xeon (AVX-512) machines this project runs on.  A new
kind's entry is written by this script run on fdc7f62's package (a ``git worktree`` of it,
on ``PYTHONPATH``), then checked by the test on the current code.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from protocolscope import TrainConfig, train, train_population
from protocolscope.runs.storage import cpu_kind as cpu_key  # the key of an entry

DATA = Path(__file__).parent / "data" / "golden_curves.json"

#: (name, config fields, population seeds or None)
CASES = [
    ("switch_dial", dict(game="switch", method="dial"), None),
    ("switch_rial", dict(game="switch", method="rial"), None),
    ("switch_nocomm", dict(game="switch", method="nocomm"), None),
    ("switch_rial_ns", dict(game="switch", method="rial", share_parameters=False), None),
    ("colourdigit_dial", dict(game="colour-digit", method="dial"), None),
    ("multistep_rial", dict(game="multi-step", method="rial"), None),
    # what --preset original meant at fdc7f62 (the first release's combination)
    ("parity_dial_original", dict(game="parity", method="dial", optimizer="graves",
                                  bn_eval="batch", message_relu=True, target_messages="own",
                                  rial_avg_q=True, grad_clip=0.0, grad_clip_value=10.0,
                                  loss_scale=0.5, threshold=0.5), None),
    ("switch_dial_pop", dict(game="switch", method="dial"), [0, 1]),
    ("colourdigit_rial_pop", dict(game="colour-digit", method="rial"), [0, 1]),
]


def _config(fields: dict) -> TrainConfig:
    base = dict(hidden=24, batch_size=16, epochs=24, eval_every=8, eval_episodes=64,
                target_update=5)
    return TrainConfig.from_dict({**base, **fields})


def _checksum(net: torch.nn.Module) -> str:
    """The float64 sum of every parameter, as its exact hex string."""
    return float(sum(p.detach().double().sum() for p in net.parameters())).hex()


def _rows(result) -> list[dict]:
    return [{k: (float(v).hex() if isinstance(v, float) and math.isfinite(v) else v)
             for k, v in row.items() if k != "wall_s"} for row in result.history]


def curves() -> dict[str, dict]:
    """Every case's metrics rows (floats as exact hex strings) and weight checksum."""
    out = {}
    for name, fields, seeds in CASES:
        cfg = _config(fields)
        if seeds is None:
            results = {name: train(cfg, quiet=True)}
        else:
            results = {f"{name}_s{s}": r for s, r in
                       zip(seeds, train_population(cfg, seeds, quiet=True), strict=True)}
        for key, result in results.items():
            out[key] = {"rows": _rows(result), "weights": _checksum(result.checkpoint.net)}
    return out


if __name__ == "__main__":
    entries = json.loads(DATA.read_text()) if DATA.is_file() else {}
    entries[cpu_key()] = curves()
    DATA.write_text(json.dumps(entries, indent=1, sort_keys=True) + "\n")
    print(f"wrote the {cpu_key()!r} entry of {DATA}")
