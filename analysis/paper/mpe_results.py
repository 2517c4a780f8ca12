"""The MPE results of docs/results.md ("Someone else's environment: MPE").

    python analysis/paper/mpe_results.py [--games mpe-speaker-listener mpe-reference]
                                         [--episodes 100] [--at EPOCH]
                                         [--collect RUNS_DIR --game G [--as VARIANT]]
    python analysis/paper/mpe_results.py --evaluate CKPT_OR_RUN_DIR ... [--episodes 1000]
                                         [--code-episodes 300]

Per game and method, over its three seeds (mean +- sample std, ddof = 1): the final test
normalised reward (the mean of the last five evaluations, the convention of
docs/results.md), the last and the best evaluation, each seed's final, and the final in
the environment's own units; the curves are ``analysis/results/<prefix>_<method>_s<seed>.csv``
(prefix ``mpe_speaker_listener`` / ``mpe_reference``), and the variant rows: ``dialsigma05``
(DIAL trained with sigma = 0.5), ``dialsigma0pa`` (sigma = 0 and per-agent batch norm
statistics, 600 epochs), ``dialwarm`` (DIAL started from the scripted-speaker listener,
``--init-from``) and ``scripted`` (the game option ``speaker=scripted``: the
listener learns against the scripted speaker, its ceiling); for reference also
``scriptedlong`` (the scripted-speaker stage, three seeds, 3,000 epochs), ``dialtwostage``
(DIAL started from each seed's own ``scriptedlong`` agents) and ``nocommlong`` (NoComm to
the same total budget).  ``--at EPOCH`` reads the
curves up to that epoch (a run that went on past it, read where the others stopped).
Then each shipped checkpoint (``trained/<prefix>_<method>``, seed 0) is played in the
original, unwrapped mpe2 environment (:func:`protocolscope.interop.unwrapped.play_unwrapped`)
beside ``evaluate`` on the same seeds.  ``--collect DIR --game G`` first copies a finished
sweep's curves (``DIR/method=M,seed=S/metrics.csv``) into ``analysis/results/``; with
``--as VARIANT``, a one-method sweep's or a population's (``DIR/seed=S``, ``DIR/seed-S`` or
``DIR/*,seed=S``) as that variant's.
``--evaluate PATH ...`` instead scores checkpoints (a file, a run directory, every
``*/checkpoint.pt`` of a sweep's, or a glob pattern's matches) on ``--episodes`` test
episodes, seed 11, with what the words are worth and the bits they carry
(:func:`evaluate_checkpoints`).
"""

from __future__ import annotations

import argparse
import csv
import glob
import shutil
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import RESULTS, TRAINED

METHODS = ("dial", "rial", "nocomm")
#: rows of curves only (no shipped checkpoint): DIAL with the training noise sigma = 0.5
VARIANTS = ("dialsigma05", "dialsigma0pa", "scripted", "dialb16", "nocommb16", "scriptedb16",
            "dialwarm", "scriptedlong", "dialtwostage", "nocommlong")
SEEDS = (0, 1, 2)
GAMES = ("mpe-speaker-listener", "mpe-reference")
#: the final is the mean of this many last evaluations
LAST = 5


def prefix(game: str) -> str:
    return game.replace("-", "_")


def curve(game: str, method: str, seed: int,
          at: int | None = None) -> list[dict[str, str]] | None:
    path = RESULTS / f"{prefix(game)}_{method}_s{seed}.csv"
    if not path.exists():
        return None
    with open(path, encoding="utf-8") as fh:
        rows = [r for r in csv.DictReader(fh) if r.get("test_normalised")
                and (at is None or int(r["epoch"]) <= at)]
    return rows or None


def mean_std(xs: list[float]) -> str:
    if len(xs) < 2:
        return f"{xs[0]:+.3f} (1 seed)" if xs else "-"
    return f"{statistics.mean(xs):+.3f} +- {statistics.stdev(xs):.3f}"


def collect(runs: Path, game: str, variant: str | None = None) -> None:
    for method in METHODS if variant is None else (variant,):
        for seed in SEEDS:
            # a sweep's run, or with a variant a one-method sweep's or a population's member
            names = ([f"seed={seed}", f"seed-{seed}", f"*,seed={seed}"] if variant
                     else [f"method={method},seed={seed}"])
            found = [m for n in names for m in sorted(runs.glob(f"{n}/metrics.csv"))]
            if len(found) > 1:
                sys.exit(f"mpe_results: {runs} holds several runs of seed {seed}: "
                         f"{', '.join(str(f.parent.name) for f in found)}")
            if found:
                shutil.copyfile(found[0], RESULTS / f"{prefix(game)}_{method}_s{seed}.csv")
                print(f"copied {found[0]}")


def table(game: str, low: float, at: int | None = None) -> None:
    upto = "" if at is None else f" up to epoch {at}"
    print(f"\n{game} (3 seeds each; final = mean of the last {LAST} evaluations{upto})")
    print("| method | seeds | epochs | final (normalised) | last | best | per seed (final) "
          "| final, environment return |")
    print("|---|---|---|---|---|---|---|---|")
    for method in METHODS + VARIANTS:
        rows = [r for r in (curve(game, method, s, at) for s in SEEDS) if r is not None]
        if not rows:
            if method in METHODS:
                print(f"| {method} | 0 | - | - | - | - | - | - |")
            continue
        final = [statistics.mean(float(x["test_normalised"]) for x in r[-LAST:]) for r in rows]
        last = [float(r[-1]["test_normalised"]) for r in rows]
        best = [max(float(x["test_normalised"]) for x in r) for r in rows]
        env = [statistics.mean(float(x["test_reward"]) for x in r[-LAST:]) + low for r in rows]
        epochs = "/".join(sorted({r[-1]["epoch"] for r in rows}))
        print(f"| {method} | {len(rows)} | {epochs} | {mean_std(final)} | {mean_std(last)} | "
              f"{mean_std(best)} | {' / '.join(f'{x:+.2f}' for x in final)} | "
              f"{statistics.mean(env):.2f} |")


def unwrapped(game: str, episodes: int) -> None:
    from protocolscope import evaluate, load_checkpoint
    from protocolscope.interop.unwrapped import play_unwrapped

    for method in METHODS:
        path = TRAINED / f"{prefix(game)}_{method}" / "checkpoint.pt"
        if not path.exists():
            print(f"{game} {method}: no shipped checkpoint ({path})")
            continue
        ckpt = load_checkpoint(path)
        batched = evaluate(ckpt, episodes=episodes, seed=11)
        played = play_unwrapped(ckpt, n_episodes=episodes, seed=11)
        print(f"{game} {method:>6} seed 0 on {episodes} test episodes: evaluate "
              f"{batched['normalised_reward']:+.4f}, unwrapped mpe2 "
              f"{played['normalised_reward']:+.4f} (environment return "
              f"{played['env_return']:.3f})")


def checkpoints_at(path: Path) -> list[Path]:
    """A checkpoint file, a run's ``checkpoint.pt``, every ``*/checkpoint.pt`` of a sweep or
    population directory, or those of every match of a glob pattern."""
    if path.is_file():
        return [path]
    if (path / "checkpoint.pt").is_file():
        return [path / "checkpoint.pt"]
    if path.is_dir():
        return sorted(path.glob("*/checkpoint.pt"))
    return [c for match in sorted(glob.glob(str(path))) for c in checkpoints_at(Path(match))]


def evaluate_checkpoints(paths: list[Path], episodes: int, code_episodes: int = 300) -> None:
    """Each checkpoint (a file, or every ``*/checkpoint.pt`` of a run directory) on the
    same ``episodes`` test episodes (seed 11), and the mean +- sample std over them; for a
    method that speaks, also with the heard words shuffled across episodes
    (:func:`~protocolscope.analysis.message_ablation`), whose drop is what the words are
    worth to the listeners, and, over ``code_episodes`` sampled episodes (seed 0), the
    bits the words carry about their meaning
    (:func:`~protocolscope.analysis.message_state_information`, with its shuffled
    baseline) and, for DIAL, the largest gap between two meanings' mean activations
    before the channel (:func:`~protocolscope.analysis.activation_separation`)."""
    from protocolscope import evaluate, load_checkpoint, sample_episodes
    from protocolscope.analysis import (
        activation_separation,
        message_ablation,
        message_state_information,
    )

    for path in paths:
        found = checkpoints_at(path)
        if not found:
            sys.exit(f"mpe_results: no checkpoint at {path}")
        scores, drops, bits = [], [], []
        for ckpt_path in found:
            ckpt = load_checkpoint(ckpt_path)
            scores.append(evaluate(ckpt, episodes=episodes, seed=11)["normalised_reward"])
            line = f"{ckpt_path} (epoch {ckpt.epoch}): {scores[-1]:+.3f}"
            if ckpt.config.method != "nocomm":
                drops.append(message_ablation(ckpt, "shuffle", episodes, seed=11).drop)
                line += f", words shuffled: drop {drops[-1]:+.3f}"
                record = sample_episodes(ckpt, code_episodes, seed=0)
                info = message_state_information(record)
                bits.append(info.mi_bits)
                line += (f"; {info.mi_bits:.3f} bits about {info.state} (shuffled "
                         f"{info.baseline_mean_bits:.3f}, {code_episodes} episodes)")
                if ckpt.config.method == "dial":
                    gap = activation_separation(record, info.state).gap
                    line += f", activation gap {gap:.2f} (sigma {ckpt.config.sigma:g})"
            print(f"{line} ({episodes} test episodes)")
        print(f"{path}: {mean_std(scores)}" + (f", drop {mean_std(drops)}" if drops else "")
              + (f", bits {mean_std(bits)}" if bits else "") + f" ({len(scores)} checkpoints)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--games", nargs="+", choices=GAMES, default=list(GAMES))
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--collect", type=Path, metavar="RUNS_DIR")
    parser.add_argument("--game", choices=GAMES, help="the game of --collect's runs")
    parser.add_argument("--as", dest="variant", choices=VARIANTS,
                        help="--collect a one-method sweep or a population (DIR/seed=S, "
                             "DIR/seed-S) as this variant")
    parser.add_argument("--at", type=int, metavar="EPOCH",
                        help="read the curves up to this epoch")
    parser.add_argument("--no-unwrapped", action="store_true",
                        help="only the tables (no mpe2 needed)")
    parser.add_argument("--evaluate", type=Path, nargs="+", metavar="CKPT_OR_RUN_DIR",
                        help="only evaluate these checkpoints (a file, a run directory, a "
                             "sweep's */checkpoint.pt, or a glob pattern's) on --episodes test "
                             "episodes, seed 11")
    parser.add_argument("--code-episodes", type=int, default=300, metavar="N",
                        help="--evaluate: sampled episodes (seed 0) for the bits the words "
                             "carry")
    args = parser.parse_args()
    if args.evaluate:
        evaluate_checkpoints(args.evaluate, args.episodes, args.code_episodes)
        return
    if args.collect is not None:
        if args.game is None:
            parser.error("--collect needs --game")
        collect(args.collect, args.game, args.variant)
    from protocolscope.games.mpe import REFERENCE_DEFAULTS

    for game in args.games:
        table(game, REFERENCE_DEFAULTS[(game, 25)][0], args.at)
    if not args.no_unwrapped:
        for game in args.games:
            unwrapped(game, args.episodes)


if __name__ == "__main__":
    main()
