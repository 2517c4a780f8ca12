"""The emergent-communication metrics of the shipped checkpoints (docs/analysis.md, section 8).

    python analysis/paper/trained_metrics.py

For each checkpoint: 1000 greedy episodes (seed 0, held-out split), then per sender the
message entropy, the information the messages carry about the feature they say most about
(with its permutation baseline and the most there is to say), and the instantaneous
coordination of the listeners, plain and given their own observed features.
"""

import sys
from pathlib import Path

from protocolscope.analysis import (
    instantaneous_coordination,
    message_entropy,
    most_informative_feature,
    signalling_information,
)
from protocolscope.execution.play import load_episodes
from protocolscope.runs.rundir import CHECKPOINT_FILE

TRAINED = Path(__file__).resolve().parents[2] / "trained"
OUTPUTS = ()  # the table goes to stdout; a missing checkpoint is a one-line error
RUNS = [("parity_dial", [0]), ("switch3_dial", [None]), ("switch3_dialsigma0", [None]),
        ("colourdigit_dial", [0, 1]), ("colourdigit_dialns", [0, 1]),
        ("multistep_dial_s1", [0, 1])]


def main() -> int:
    missing = [name for name, _ in RUNS if not (TRAINED / name / CHECKPOINT_FILE).is_file()]
    if missing:
        print(f"trained_metrics: error: no trained/{missing[0]}/checkpoint.pt", file=sys.stderr)
        return 2
    for name, senders in RUNS:
        ep = load_episodes(TRAINED / name, n_episodes=1000, seed=0)
        unit = "episode" if name.startswith("multistep") else "step"  # the 4-step code word
        for a in senders:
            f = most_informative_feature(ep, a)
            sig = signalling_information(ep, f, a, unit=unit)
            ic = instantaneous_coordination(ep, a)
            icg = instantaneous_coordination(ep, a, given=list(ep.observed_features))
            print(f"{name:18s} {'all' if a is None else a:>3}  "
                  f"H={message_entropy(ep, a, unit).value:.3f}  "
                  f"I(m;{f})={sig.value:.3f} ({sig.baseline_mean:.3f}) of "
                  f"{sig.upper_bound:.3f}  IC={ic.value:.3f} ({ic.baseline_mean:.3f})  "
                  f"IC|obs={icg.value:.3f} ({icg.baseline_mean:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
