"""Calibrate protocolscope/training/memory.py: peak RSS of real configurations against the estimate.

    python analysis/bench/measure_memory.py          # about 3 minutes on 2 cores, ~5 GB at peak

Each configuration runs in a fresh process: build the learner, clear the peak RSS
(/proc/self/clear_refs, Linux), train two epochs and evaluate once, then print the
peak RSS above the RSS before training, per T*B*n*H float, next to the estimate.
"""

from __future__ import annotations

import json
import subprocess
import sys

CONFIGS = [
    {"game": "switch", "batch_size": 32, "eval_episodes": 10},
    {"game": "switch", "batch_size": 2048, "eval_episodes": 10},
    {"game": "switch", "batch_size": 8192, "eval_episodes": 10},
    {"game": "switch", "n_agents": 4, "hidden": 256, "batch_size": 4096, "eval_episodes": 10},
    {"game": "switch", "method": "rial", "batch_size": 4096, "eval_episodes": 10},
    {"game": "switch", "share_parameters": False, "batch_size": 4096, "eval_episodes": 10},
    {"game": "parity", "batch_size": 16384, "eval_episodes": 10},
    {"game": "parity", "hidden": 512, "batch_size": 4096, "eval_episodes": 10},
    {"game": "multi-step", "batch_size": 2048, "eval_episodes": 10},
    {"game": "multi-step", "n_steps": 2, "batch_size": 4096, "eval_episodes": 10},
    {"game": "multi-step", "hidden": 64, "batch_size": 4096, "eval_episodes": 10},
    {"game": "colour-digit", "batch_size": 4096, "eval_episodes": 10},
    {"game": "colour-digit", "n_steps": 5, "batch_size": 2048, "eval_episodes": 10},
    {"game": "switch", "batch_size": 32, "eval_episodes": 65536},
    {"game": "multi-step", "batch_size": 32, "eval_episodes": 32768},
]

CHILD = r"""
import json, sys, torch
from protocolscope import TrainConfig
from protocolscope.execution.evaluate import evaluate_network
from protocolscope.training.learner import Learner
from protocolscope.training.memory import estimate_memory

def rss(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024

cfg = TrainConfig(**json.loads(sys.argv[1]))
torch.set_num_threads(1)
game = cfg.make_game()
learner = Learner(cfg, game)
gen = torch.Generator().manual_seed(0)
open("/proc/self/clear_refs", "w").write("5")
base = rss("VmRSS")
for _ in range(2):
    learner.train_epoch(gen)
evaluate_network(learner.net, game, cfg.method, learner.dru, episodes=cfg.eval_episodes, seed=1)
unit = game.n_steps * cfg.batch_size * game.n_agents * cfg.hidden * 4
print(json.dumps({"measured_mb": (rss("VmHWM") - base) / 2**20,
                  "per_float": (rss("VmHWM") - base) / unit,
                  "estimate_mb": estimate_memory(cfg).total / 2**20}))
"""


def main() -> None:
    for cfg in CONFIGS:
        out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(cfg)], check=True,
                             capture_output=True, text=True).stdout
        row = json.loads(out)
        print(f"{json.dumps(cfg):<90} measured {row['measured_mb']:7.0f} MB "
              f"({row['per_float']:5.1f}/float)  estimate {row['estimate_mb']:7.0f} MB")


if __name__ == "__main__":
    main()
