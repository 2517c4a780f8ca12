"""The ``protocolscope`` command line.

Every subcommand is a small function ``cmd_<name>(args)``; bad input raises
:class:`~protocolscope.errors.ProtocolscopeError`, which :func:`main` prints as one
line (``protocolscope: error: ...``) with exit status 2.  ``--debug`` shows the
traceback instead.  An OS error that escapes a command (every write of an output
is meant to be turned into a :class:`ProtocolscopeError` where it happens) is printed
the same way, naming its path.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import protocolscope
from protocolscope.config import (
    CHOICES,
    FIELD_GROUPS,
    FIELD_HELP,
    METHODS,
    PRESETS,
    TrainConfig,
    config_fields,
)
from protocolscope.errors import ProtocolscopeError, require
from protocolscope.execution.play import random_policy_reward
from protocolscope.games import GAMES, make_game
from protocolscope.sweep.backends import BACKENDS, DEFAULT_BACKEND, SlurmOptions
from protocolscope.training.runoptions import RunOptions
from protocolscope.training.signals import Interrupted, stopped_message

#: TrainConfig fields whose flag is not simply --field-name
FLAG_NAMES = {"n_agents": "--agents", "n_steps": "--steps", "message_bits": "--bits"}


def seed_value(text: str) -> int:
    """argparse type of a ``--seed``: an integer torch can seed with (and add offsets to)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid int value: {text!r}") from None
    if not 0 <= value < 2**63:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2**63), got {value}")
    return value


@dataclasses.dataclass(frozen=True)
class PathArg:
    """argparse type of a path argument: the text unchanged, plus what the path is for.

    ``role`` is ``"input"`` (read) or ``"output"`` (written); ``holds`` names what the
    path is: an input ``"checkpoint"``, ``"run"`` (a run, sweep or analysis directory, a
    checkpoint or an episodes ``.npz``), ``"spec"`` or ``"mnist"`` (a directory of IDX
    files); an output ``"file"``, ``"dir"``, ``"run"`` (a run directory) or ``"sweep"``.
    tests/error_matrix.py finds every path argument of every command by this type and
    tries each kind of bad path on it.
    """

    role: str
    holds: str

    @property
    def __name__(self) -> str:  # argparse names a type in its messages
        return f"{self.role} path"

    def __call__(self, text: str) -> str:
        return text


def machine_cores() -> int:
    """The cores this process may run on (its CPU affinity; else ``os.cpu_count()``)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def check_threads(threads: int) -> None:
    """Refuse ``--threads`` above the machine's cores: the threads would take turns on the
    cores and every matrix product would wait for the slowest (2 epochs of switch took
    19.7 s with 999 threads on 2 cores, issue 30)."""
    cores = machine_cores()
    require(threads <= cores, f"--threads {threads} is more than the {cores} cores of this "
                              "machine: the threads would take turns on the cores and training "
                              "would slow down many times over; use at most "
                              f"--threads {cores}")


def check_output(path: str | Path, overwrite: bool) -> None:
    """Refuse an output file that exists unless ``overwrite``; then check it can be written."""
    from protocolscope.runs.storage import check_writable

    require(overwrite or not os.path.lexists(path),
            f"{path} already exists; use --overwrite to replace it")
    check_writable(path)


def check_output_dir(path: str | Path, overwrite: bool) -> None:
    """Refuse an output directory that holds files unless ``overwrite``."""
    path = Path(path)
    require(not path.exists() or path.is_dir(), f"cannot create output directory {path}: "
                                                "it is a file")
    try:
        full = path.is_dir() and any(path.iterdir())
    except OSError as err:
        raise ProtocolscopeError(f"cannot read output directory {path}: {err.strerror}") from None
    require(overwrite or not full,
            f"{path} already holds files; use --overwrite to replace them")


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors in the same one-line style."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"protocolscope: error: {message}\n")


def cmd_games(args: argparse.Namespace) -> int:
    for name, cls in GAMES.items():
        print(f"{name}: {cls.description}")
        for spec in cls.options:
            print(f"    {spec.name} (default {spec.default!r}): {spec.help}")
    return 0


def cmd_rollout(args: argparse.Namespace) -> int:
    """Random-policy baseline of every game, normalised by its oracle."""
    # every game whose package is installed (the MPE games need mpe2)
    names = args.games or [n for n in GAMES if getattr(GAMES[n], "available", lambda: True)()]
    if args.mnist_dir:  # read first, and refused where no game would read it
        from protocolscope.games.mnist import load_mnist

        load_mnist(args.mnist_dir)
        require(any(hasattr(make_game(name), "mnist_dir") for name in names),
                f"--mnist-dir {args.mnist_dir}: none of {', '.join(names)} reads MNIST digits")
    rows = []
    for name in names:
        game = make_game(name)
        if args.mnist_dir and hasattr(game, "mnist_dir"):
            game = make_game(name, mnist_dir=args.mnist_dir)
        reward = random_policy_reward(game, args.episodes, args.seed)
        rows.append({"game": name, "mean_reward": reward,
                     "oracle_reward": game.oracle_reward(),
                     "normalised_reward": reward / game.oracle_reward()})
        print(f"{name:>13}: random policy {reward:+.3f}, oracle {game.oracle_reward():.3f}, "
              f"normalised {reward / game.oracle_reward():+.3f}")
    if args.json:
        print(json.dumps(rows))
    return 0


def add_config_flags(p: argparse.ArgumentParser) -> dict[str, Any]:
    """One flag per TrainConfig setting (game is positional, sharing is --no-sharing), in
    the argument groups of :data:`~protocolscope.config.FIELD_GROUPS`; returns the groups
    by name (the caller adds the output flags to ``"output"``).

    A flag left out is absent from the namespace (``SUPPRESS``), so that
    :func:`config_from_args` can tell an explicit value from a default: explicit
    flags win over ``--preset``.
    """
    groups = {name: p.add_argument_group(name) for name in FIELD_GROUPS}
    where = {field: groups[name] for name, fields in FIELD_GROUPS.items() for field in fields}
    where["game"].add_argument("game", metavar="GAME", help=f"one of: {', '.join(GAMES)}")
    original = where["bn_eval"]
    original.add_argument("--preset", choices=tuple(PRESETS), default=None,
                          help="a named combination of settings, explicit flags win: "
                               "'paper' (the paper's text), 'original' (the original code's "
                               "final release), 'first-release' (its first public commit)")
    where["method"].add_argument(
        "--method", choices=METHODS, default=argparse.SUPPRESS,
        help="dial, rial, nocomm, pg (actor-critic policy gradient) or gumbel (DIAL with a "
             "Gumbel-softmax channel); default: dial")
    where["share_parameters"].add_argument(
        "--no-sharing", dest="share_parameters", action="store_false",
        default=argparse.SUPPRESS, help="one network per agent (the paper's -NS)")
    types = {"int": int, "float": float, "str": str, "int | None": int,
             "float | None": float, "str | None": str}
    where["game_params"].add_argument(
        "--game-param", dest="game_params", type=game_param, action="append",
        default=argparse.SUPPRESS, metavar="NAME=VALUE", help=FIELD_HELP["game_params"])
    for f in config_fields():
        if f.name in ("game", "method", "share_parameters", "game_params"):
            continue
        group = where[f.name]
        flag = FLAG_NAMES.get(f.name, "--" + f.name.replace("_", "-"))
        text = FIELD_HELP.get(f.name, "") + ("" if f.default is None
                                             else f" (default: {f.default})")
        if str(f.type) == "bool":
            group.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction,
                               default=argparse.SUPPRESS, help=text)
            continue
        kind = {"mnist_dir": PathArg("input", "mnist"),
                "init_from": PathArg("input", "checkpoint")}.get(f.name, types[str(f.type)])
        group.add_argument(flag, dest=f.name, type=kind, default=argparse.SUPPRESS,
                           choices=CHOICES.get(f.name), metavar=f.name.split("_")[-1].upper(),
                           help=text)
    return groups


def add_rollout_flags(p: argparse.ArgumentParser, evaluate: bool = False) -> None:
    """What ``evaluate`` and ``sample`` share: a checkpoint and which episodes to play."""
    p.add_argument("checkpoint", metavar="CKPT", type=PathArg("input", "checkpoint"))
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=seed_value, default=0)
    p.add_argument("--split", choices=("train", "test"), default="test",
                   help="MNIST digits: held-out (test, default) or training")
    if evaluate:
        p.add_argument("--channel", choices=("discrete", "training", "continuous"),
                       default=None,
                       help="DIAL channel: thresholded (execution), noisy (training) or "
                            "the noiseless training channel ('continuous', the original's "
                            "first release); default: the checkpoint's test_channel")
    else:
        p.add_argument("--channel", choices=("discrete", "training"), default="discrete",
                       help="DIAL channel: thresholded (execution) or noisy (training)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default: cpu)")


def game_param(text: str) -> tuple[str, Any]:
    """argparse type of ``--game-param``: ``NAME=VALUE``, VALUE read as JSON, else a string."""
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"a game option is NAME=VALUE, got {text!r}")
    try:
        return name.strip(), json.loads(value)
    except ValueError:
        return name.strip(), value


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    names = [f.name for f in config_fields()]
    given = {name: getattr(args, name) for name in names if hasattr(args, name)}
    if "game_params" in given:
        names = [name for name, _ in given["game_params"]]
        twice = sorted({name for name in names if names.count(name) > 1})
        require(not twice, f"--game-param {twice[0] if twice else ''} is given twice")
        given["game_params"] = dict(given["game_params"])
    if args.preset is not None:
        return TrainConfig.from_preset(args.preset, **given)
    return TrainConfig(**given)


def seed_list(text: str) -> list[int]:
    """argparse type of ``--seeds``: "0-7", "0,3,5" or a mix ("0-2,5")."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            first, last = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"seeds are a list such as 0-7 or 0,3,5, got {text!r}") from None
        if not 0 <= first <= last < 2**63:
            raise argparse.ArgumentTypeError(
                f"seed range {part!r} must be LOW-HIGH with 0 <= LOW <= HIGH")
        seeds += range(first, last + 1)
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"seeds repeat in {text!r}")
    return seeds


def cmd_train(args: argparse.Namespace) -> int:
    """Train one run or a population; a stop signal (SIGTERM, SIGINT, SIGUSR1) checkpoints
    the current epoch and exits with 128 + signum (:mod:`protocolscope.training.signals`)."""
    from protocolscope.training import signals
    from protocolscope.training.loop import TrainingStopped, member_dir, train, train_population

    config = config_from_args(args)
    check_threads(config.threads)
    if config.mnist_dir is not None:  # its files are read now (and kept), before DIR is made
        from protocolscope.games.mnist import load_mnist

        load_mnist(config.mnist_dir)
    if config.init_from is not None and not args.resume:  # a bad file: before DIR is made
        from protocolscope.runs.checkpoint import initial_weights
        from protocolscope.runs.rundir import init_checkpoint

        game = config.make_game()
        for seed in args.seeds or [config.seed]:
            initial_weights(init_checkpoint(config.init_from, seed), config, game)
    options = dict(resume=args.resume, overwrite=args.overwrite, quiet=args.quiet,
                   **RunOptions.from_args(args).train_kwargs())
    if args.seeds is not None and hasattr(args, "seed"):
        raise ProtocolscopeError("choose one of --seed and --seeds")
    restore = signals.install(idle="raise")
    try:
        if args.seeds is None:
            results = [train(config, args.out, **options)]
            outs = [args.out]
        else:
            results = train_population(config, args.seeds, args.out, **options)
            outs = [member_dir(args.out, s) for s in args.seeds]
    except TrainingStopped as err:
        signum = signals.received()
        if signum is None:  # request_stop() from elsewhere in this process
            raise
        print(f"protocolscope: {signals.stopped_message(signum, str(err))}", file=sys.stderr)
        return 128 + signum
    finally:
        restore()
    if not args.quiet:
        for result, out in zip(results, outs, strict=True):
            final = result.final
            state = f"; diverged, stopped at epoch {final['epoch']}" if result.extra.get(
                "diverged") else ""
            print(f"{config.game}/{config.method} seed {result.config.seed}: epoch "
                  f"{final['epoch']}, test normalised reward {final['test_normalised']:.3f}, "
                  f"{result.wall_s:.1f} s{state}; wrote {out}")
    return 0


#: ``protocolscope sweep``'s Slurm flags: SlurmOptions field -> (flag, type, metavar, help)
SLURM_FLAGS = {
    "partition": ("--partition", str, "NAME", "Slurm partition (default: the cluster's)"),
    "time": ("--time", str, "TIME", "time limit of a task, minutes or [D-]HH:MM:SS; a task "
             "that reaches it requeues itself from its checkpoint"),
    "cpus_per_task": ("--cpus-per-task", int, "N", "CPUs of a task (default: threads)"),
    "mem": ("--mem", str, "SIZE", "memory of a task, e.g. 4G (default: the cluster's)"),
    "array_parallelism": ("--array-parallelism", int, "N",
                          "array tasks running at once (default: --workers, else all)"),
    "signal_delay_s": ("--signal-delay", int, "S",
                       "ask a task to checkpoint and requeue S seconds before its limit"),
}


def cmd_sweep(args: argparse.Namespace) -> int:
    """Every run of a TOML spec; exit status 1 when a run failed or was held by another
    process (see summary.csv), 128 + signum when a stop signal ended the sweep."""
    from protocolscope.sweep import load_spec, run_sweep
    from protocolscope.training import signals

    if args.dry_run:
        spec = load_spec(args.spec)
        for run in spec.runs:
            print(f"{Path(args.out) / run.name}: {json.dumps(run.values)}")
        print(f"{args.spec}: {len(spec.runs)} runs (dry run: nothing trained or written)")
        return 0
    slurm = {name: getattr(args, name) for name in SLURM_FLAGS}
    for name, low in (("cpus_per_task", 1), ("array_parallelism", 1), ("signal_delay_s", 1)):
        value = slurm[name]
        require(value is None or value >= low,
                f"{SLURM_FLAGS[name][0]} must be an integer >= {low}, got {value}")
    slurm["sbatch_args"] = tuple(args.sbatch_args) if args.sbatch_args else None
    slurm["wait"] = False if args.no_wait else None
    require(args.backend == "slurm" or not any(v is not None for v in slurm.values()),
            "--partition, --time, --cpus-per-task, --mem, --array-parallelism, "
            "--signal-delay, --sbatch-arg and --no-wait are for the slurm backend")
    restore = signals.install(idle="raise")
    try:
        result = run_sweep(args.spec, args.out, backend=args.backend, workers=args.workers,
                           address=args.address, quiet=args.quiet, population=args.population,
                           options=RunOptions.from_args(args), slurm=slurm)
    except signals.Interrupted as stop:  # the backend cancelled its tasks (they checkpoint)
        print("protocolscope: " + signals.stopped_message(
            stop.signum, "the runs in flight checkpoint their epoch and stop; run the sweep "
                         "again to resume them"), file=sys.stderr)
        return 128 + stop.signum
    finally:
        restore()
    held = result.count("held") + result.count("stopped")
    waiting = result.count("pending") + result.count("running")
    print(f"wrote {result.summary_path}: {result.count('done')} done, "
          f"{result.count('skipped')} skipped, {result.count('failed')} failed"
          + (f", {held} held by another process or stopped" if held else "")
          + (f", {waiting} still queued or running on Slurm" if waiting else ""))
    formed, tested = result.formed()
    if tested:
        print(f"a protocol formed in {formed} of {tested} finished runs that send messages "
              "(summary.csv, 'formed': the shuffle ablation's drop, p < 0.01)")
    return 1 if result.count("failed") or held else 0


def cmd_plot(args: argparse.Namespace) -> int:
    from protocolscope.reports.plot import plot_runs, save_figure

    check_output(args.out, args.overwrite)  # before reading every run
    plot = plot_runs(args.runs, metric=args.metric)
    save_figure(plot.figure, args.out)
    for path in plot.skipped:
        print(f"skipped {path}: no {args.metric} value yet", file=sys.stderr)
    groups = "; ".join(f"{g.label} ({len(g.runs)})" for g in plot.groups)
    print(f"wrote {args.out}: {len(plot.groups)} groups: {groups}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from protocolscope.execution.evaluate import evaluate
    from protocolscope.runs.checkpoint import load_checkpoint

    ckpt = load_checkpoint(args.checkpoint)
    result = evaluate(ckpt, episodes=args.episodes, seed=args.seed, split=args.split,
                      channel=args.channel, recalibrate=args.recalibrate,
                      bn_eval=args.bn_eval, device=args.device)
    print(json.dumps(result, indent=2))
    return 0


def cmd_sample(args: argparse.Namespace) -> int:
    from protocolscope.execution.play import sample_episodes
    from protocolscope.runs.checkpoint import load_checkpoint

    check_output(args.out, args.overwrite)  # before sampling: a bad --out would lose them
    ckpt = load_checkpoint(args.checkpoint)
    episodes = sample_episodes(ckpt, n_episodes=args.episodes, seed=args.seed,
                               channel=args.channel, split=args.split, device=args.device)
    episodes.save(args.out)
    mean = float(episodes.episode_reward.mean())
    print(f"wrote {episodes.n_episodes} episodes to {args.out} "
          f"(mean reward {mean:.3f}, normalised {mean / ckpt.game.oracle_reward():.3f})")
    return 0


def cmd_capacity(args: argparse.Namespace) -> int:
    from protocolscope.analysis.channel import (
        channel_capacity,
        check_sigma,
        distinguishable_levels,
        plot_dru_density,
    )
    from protocolscope.runs.storage import atomic_save_figure

    for sigma in args.sigma:  # every sigma, before any result is printed
        check_sigma(sigma)
    if args.plot:
        check_output(args.plot, args.overwrite)
    rows = []
    for sigma in args.sigma:
        levels = distinguishable_levels(sigma, eps=args.eps, m_range=args.m_range)
        cap = channel_capacity(sigma, m_range=args.m_range)
        rows.append({"sigma": sigma, "levels": levels.count, "m_values": list(levels.m_values),
                     "capacity_bits": cap.capacity_bits})
        print(f"sigma {sigma:g}: {levels.count} distinguishable levels (eps {args.eps:g}), "
              f"capacity {cap.capacity_bits:.3f} bits for |m| <= {args.m_range:g}")
    if args.plot:
        fig = plot_dru_density(sigmas=tuple(args.sigma), eps=args.eps)
        atomic_save_figure(fig, args.plot, dpi=120)
        print(f"wrote {args.plot}")
    if args.json:
        print(json.dumps(rows))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from protocolscope.training.bench import format_table, run_bench, write_json

    for name in ("threads", "repeats"):
        if getattr(args, name) < 1:
            raise ProtocolscopeError(f"--{name} must be a positive integer, "
                                     f"got {getattr(args, name)}")
    if args.warmup < 0:
        raise ProtocolscopeError(f"--warmup must be a non-negative integer, got {args.warmup}")
    check_threads(args.threads)
    if args.json:
        check_output(args.json, args.overwrite)  # before the minutes of benchmarking
    result = run_bench(quick=args.quick, threads=args.threads, warmup=args.warmup,
                       repeats=args.repeats,
                       sections=tuple(args.sections) if args.sections else None,
                       compile=args.compile)
    print(format_table(result))
    if args.json:
        write_json(result, args.json)
        print(f"wrote {args.json}")
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from protocolscope.reports.analyze import analyze_checkpoint
    from protocolscope.runs.checkpoint import load_checkpoint

    check_output_dir(args.out, args.overwrite)
    ckpt = load_checkpoint(args.checkpoint)
    metrics = analyze_checkpoint(ckpt, args.out, n_episodes=args.episodes, seed=args.seed,
                                 causal=not args.no_causal, device=args.device)
    print((Path(args.out) / "protocol.txt").read_text(), end="")
    print(f"wrote {', '.join(metrics['files'])} to {args.out}")
    if not args.no_report:
        from protocolscope.reports.html_report import write_report

        page = Path(args.out) / "report.html"
        write_report(args.out, page, seed=args.seed)
        print(f"report: {page} (open it in a browser)")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """One self-contained HTML page of a run, sweep, analysis directory or .npz record."""
    from protocolscope.reports.html_report import report_kind, write_report

    report_kind(args.path)  # a bad PATH first: it is the likelier mistake
    check_output(args.out, args.overwrite)
    report = write_report(args.path, args.out, n_episodes=args.episodes, seed=args.seed,
                          n_shuffles=args.shuffles, timeline_episodes=args.timeline_episodes)
    print(f"wrote {args.out}: {report.kind} report, {len(report.sections)} sections "
          f"({', '.join(report.sections)}), {report.n_images} figures")
    return 0


def cmd_timeline(args: argparse.Namespace) -> int:
    """When a run's protocol formed and whether it stayed: its snapshots, measured."""
    from protocolscope.reports.runs import (
        formed_over_training,
        snapshot_paths,
        snapshot_timeline,
    )
    from protocolscope.runs.storage import atomic_save_figure, atomic_write_text

    require(args.episodes > 0, f"--episodes must be a positive integer, got {args.episodes}")
    for path in (args.plot, args.json):  # before the minutes of sampling
        if path:
            check_output(path, args.overwrite)
    snapshot_paths(args.run)  # no run or no snapshots: one line
    timeline = snapshot_timeline(args.run, n_episodes=args.episodes, seed=args.seed)
    print(timeline.to_text())
    epochs, tests, since = formed_over_training(args.run, n_episodes=args.episodes,
                                                seed=args.seed)
    marks = " ".join(f"{e}:{'yes' if r.formed else 'no'}" for e, r in zip(epochs, tests,
                                                                          strict=True))
    print(f"\nmessages matter (shuffle drop > 0, one-sided paired t-test p < "
          f"{tests[0].alpha:g}) at each snapshot: {marks}; "
          + (f"formed from epoch {since} on" if since is not None else "not formed at the end"))
    if args.plot:
        atomic_save_figure(timeline.plot(), args.plot, dpi=120)
        print(f"wrote {args.plot}")
    if args.json:
        data = {**timeline.to_dict(), "messages_matter": {
            "epochs": epochs, "formed": [r.formed for r in tests],
            "drop": [r.drop for r in tests], "p_value": [r.p_value for r in tests],
            "formed_from": since}}
        atomic_write_text(args.json, json.dumps(data, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    """Group runs, checkpoints or records by protocol (up to relabelling)."""
    from protocolscope.reports.runs import compare_runs

    clusters = compare_runs(args.paths, n_episodes=args.episodes, seed=args.seed,
                            agents=args.agents, threshold=args.threshold)
    print(clusters.to_text())
    playable = [Path(p) for p in args.paths if Path(p).suffix != ".npz"]  # a record: no play
    formed = None
    if playable:
        from protocolscope.analysis.causal import formed_fraction
        from protocolscope.reports.crossplay import checkpoints_of
        from protocolscope.runs.checkpoint import load_checkpoint

        found = [item for p in playable for item in checkpoints_of(p)]
        formed = formed_fraction([load_checkpoint(c) for _, c in found],
                                 names=[n for n, _ in found], n_episodes=args.episodes,
                                 seed=args.seed)
        print()
        print(formed)
    if args.json:
        names = list(clusters.names)
        pairs = {f"{names[i]} ~ {names[j]}": c.to_dict()
                 for (i, j), c in clusters.comparisons.items()}
        print(json.dumps({"groups": clusters.groups(), "pairs": pairs,
                          "formed": None if formed is None else formed.to_dict()}, indent=2))
    return 0


def cmd_crossplay(args: argparse.Namespace) -> int:
    """Can the agents of two runs play together? Every ordered pair, raw and relabelled."""
    from protocolscope.reports.crossplay import crossplay_runs
    from protocolscope.runs.storage import atomic_save_figure

    if args.plot:  # before the minutes of playing
        check_output(args.plot, args.overwrite)
    result = crossplay_runs(args.runs, n_episodes=args.episodes, seed=args.seed,
                            compatible=args.compatible)
    print(result.to_text())
    if args.plot:
        atomic_save_figure(result.plot(), args.plot, dpi=120)
        print(f"wrote {args.plot}")
    if args.json:
        print(json.dumps(result.to_dict(), indent=2))
    return 0


def cmd_teach(args: argparse.Namespace) -> int:
    """Freeze each run's senders and train fresh receivers on them, beside the baselines."""
    from protocolscope.reports.crossplay import checkpoints_of, unique_names
    from protocolscope.runs.checkpoint import load_checkpoint
    from protocolscope.runs.storage import atomic_save_figure, atomic_write_text
    from protocolscope.training.teach import CONDITIONS, teach

    conditions = tuple(c.strip() for c in args.conditions.split(",") if c.strip())
    for c in conditions:
        require(c in CONDITIONS, f"--conditions: unknown condition {c!r}; choose from "
                                 f"{', '.join(CONDITIONS)}")
    for path in (args.plot, args.csv):  # before the minutes of training
        if path:
            check_output(path, args.overwrite)
    found = [item for p in args.runs for item in checkpoints_of(p)]
    result = teach([load_checkpoint(c) for _, c in found], args.epochs,
                   names=unique_names([n for n, _ in found]), conditions=conditions,
                   eval_every=args.eval_every, episodes=args.episodes, seed=args.seed)
    print(result.to_text())
    if args.csv:
        atomic_write_text(args.csv, result.to_csv())
        print(f"wrote {args.csv}")
    if args.plot:
        atomic_save_figure(result.plot(), args.plot, dpi=120)
        print(f"wrote {args.plot}")
    if args.json:
        print(json.dumps(result.to_dict(), indent=2))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Train Switch n=3 with DIAL, then print and draw its protocol."""
    from protocolscope.reports.analyze import analyze_checkpoint
    from protocolscope.runs.checkpoint import load_checkpoint
    from protocolscope.runs.rundir import CHECKPOINT_FILE
    from protocolscope.training.loop import train

    config = TrainConfig(game="switch", method="dial", n_agents=3, epochs=args.epochs,
                         eval_every=100, seed=args.seed, threads=args.threads)
    check_threads(config.threads)
    print(f"training switch n=3 with DIAL for {args.epochs} epochs (B=32) ...", flush=True)
    result = train(config, args.out, overwrite=args.overwrite, quiet=False)
    final = result.final
    print(f"test normalised reward {final['test_normalised']:.3f} after {final['epoch']} epochs "
          f"({result.wall_s:.1f} s)\n", flush=True)
    ckpt = load_checkpoint(Path(args.out) / CHECKPOINT_FILE)
    analysis_dir = Path(args.out) / "analysis"
    metrics = analyze_checkpoint(ckpt, analysis_dir, n_episodes=1000, seed=0)
    print((analysis_dir / "protocol.txt").read_text(), end="")
    print(f"wrote {', '.join(metrics['files'])} to {analysis_dir}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="protocolscope", description=protocolscope.__doc__)
    parser.add_argument("--version", action="version",
                        version=f"protocolscope {protocolscope.__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("games", help="list the games and their options")
    p.set_defaults(func=cmd_games)

    p = sub.add_parser("rollout", help="random-policy rollout of each game (a baseline)")
    p.add_argument("games", nargs="*", metavar="GAME", help="games to roll out (default: all)")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=seed_value, default=0)
    p.add_argument("--mnist-dir", default=None, type=PathArg("input", "mnist"),
                   help="directory of MNIST IDX files")
    p.add_argument("--json", action="store_true", help="also print the results as JSON")
    p.set_defaults(func=cmd_rollout)

    p = sub.add_parser("train", help=f"train agents with one of the {len(METHODS)} methods "
                                     f"({', '.join(METHODS)})")
    groups = add_config_flags(p)
    groups["runtime"].add_argument(
        "--seeds", type=seed_list, default=None, metavar="LIST",
        help="train a population, one run per seed, in one process: 0-7 or 0,3,5 "
             "(docs/population.md)")
    output = groups["output"]
    output.add_argument("--out", required=True, metavar="DIR", type=PathArg("output", "run"),
                        help="run directory (with --seeds: one DIR/seed-K per seed)")
    output.add_argument("--resume", action="store_true", help="continue the run in DIR")
    output.add_argument("--overwrite", action="store_true", help="replace the run in DIR")
    RunOptions.add_flags(output)
    output.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("sweep", help="train every run of a TOML sweep spec (docs/sweeps.md)")
    p.add_argument("spec", metavar="SPEC.toml", type=PathArg("input", "spec"))
    p.add_argument("--out", required=True, metavar="DIR", type=PathArg("output", "sweep"),
                   help="one run directory per run (an existing sweep is resumed)")
    p.add_argument("--dry-run", action="store_true",
                   help="read and check the spec, list its runs; train and write nothing")
    p.add_argument("--backend", choices=tuple(BACKENDS), default=DEFAULT_BACKEND,
                   help="local: a process pool; ray: one Ray task per task; slurm: one "
                        "Slurm array task per task, through submitit (default: "
                        f"{DEFAULT_BACKEND}; docs/sweeps.md)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="tasks at a time (default: one run per core)")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="Ray cluster to use (auto, ray://HOST:10001); default: a local one")
    RunOptions.add_flags(p)
    slurm = p.add_argument_group("slurm backend (also a [slurm] table in the spec; "
                                 "flags win)")
    defaults = SlurmOptions()
    for name, (flag, kind, metavar, text) in SLURM_FLAGS.items():
        default = getattr(defaults, name)
        shown = f" [default: {default}]" if default is not None else ""
        slurm.add_argument(flag, dest=name, type=kind, default=None, metavar=metavar,
                           help=text + shown)
    slurm.add_argument("--sbatch-arg", dest="sbatch_args", action="append", default=None,
                       metavar="ARG", help="an extra sbatch argument, --name=value or --flag "
                                           "(repeatable)")
    slurm.add_argument("--no-wait", action="store_true",
                       help="submit and return; rerun the sweep to collect the jobs")
    p.add_argument("--no-population", dest="population", action="store_false",
                   help="one run per worker; by default the runs that differ only in their "
                        "seed train as one population (docs/population.md)")
    p.add_argument("--quiet", action="store_true", help="report only failures")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("plot", help="learning curves: mean +- std over seeds per config")
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", type=PathArg("input", "run"),
                   help="run or sweep directories")
    p.add_argument("--out", required=True, metavar="FIG.png", type=PathArg("output", "file"))
    p.add_argument("--overwrite", action="store_true", help="replace an existing FIG.png")
    p.add_argument("--metric", default="test_normalised",
                   choices=("train_reward", "test_reward", "test_normalised", "loss", "wall_s",
                            "valid_reward", "valid_normalised"))
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("evaluate", help="greedy evaluation of a checkpoint, as JSON")
    add_rollout_flags(p, evaluate=True)
    p.add_argument("--bn-eval", choices=("running", "batch"), default=None,
                   help="batch norm statistics at evaluation (default: the checkpoint's)")
    p.add_argument("--recalibrate", action="store_true",
                   help="re-estimate the message batch norm statistics on the discrete "
                        "channel first (DIAL; docs/learners.md)")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("sample", help="record greedy episodes of a checkpoint to .npz")
    add_rollout_flags(p)
    p.add_argument("--out", required=True, metavar="FILE.npz", type=PathArg("output", "file"))
    p.add_argument("--overwrite", action="store_true", help="replace an existing FILE.npz")
    p.set_defaults(func=cmd_sample)

    p = sub.add_parser("capacity", help="DRU channel: distinguishable levels and capacity")
    p.add_argument("--sigma", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    p.add_argument("--eps", type=float, default=0.1)
    p.add_argument("--m-range", type=float, default=10.0)
    p.add_argument("--plot", metavar="FILE.png", default=None, type=PathArg("output", "file"))
    p.add_argument("--overwrite", action="store_true", help="replace an existing FILE.png")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_capacity)

    p = sub.add_parser("bench", help="training speed against the machine's FLOP bound")
    p.add_argument("--quick", action="store_true", help="one tiny setting per section")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--json", metavar="FILE", default=None, type=PathArg("output", "file"))
    p.add_argument("--overwrite", action="store_true", help="replace an existing FILE")
    p.add_argument("--section", action="append", dest="sections",
                   choices=("methods", "agents", "batch", "population"),
                   help="run only this section (repeatable; default: all)")
    p.add_argument("--compile", action="store_true",
                   help="time every row compiled too (TrainConfig.compile), beside eager; "
                        "each row compiles first (minutes)")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("analyze", help="protocol, figures and metrics of a checkpoint")
    p.add_argument("checkpoint", metavar="CKPT", type=PathArg("input", "checkpoint"))
    p.add_argument("--out", required=True, metavar="DIR", type=PathArg("output", "dir"))
    p.add_argument("--overwrite", action="store_true",
                   help="write into DIR even if it already holds files")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=seed_value, default=0)
    p.add_argument("--no-causal", action="store_true", help="skip the intervention metrics")
    p.add_argument("--no-report", action="store_true", help="do not write DIR/report.html")
    p.add_argument("--device", default="cpu", help="where the rollouts run: cpu, cuda or cuda:N")
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser("report", help="one self-contained HTML page of a run, sweep or record")
    p.add_argument("path", metavar="PATH", type=PathArg("input", "run"),
                   help="a run directory, a sweep directory, an analyze directory or an "
                        "episodes .npz")
    p.add_argument("--out", required=True, metavar="REPORT.html",
                   type=PathArg("output", "file"))
    p.add_argument("--overwrite", action="store_true", help="replace an existing REPORT.html")
    p.add_argument("--episodes", type=int, default=1000,
                   help="greedy episodes sampled from each checkpoint")
    p.add_argument("--seed", type=seed_value, default=0)
    p.add_argument("--shuffles", type=int, default=20, help="permutations per baseline")
    p.add_argument("--timeline-episodes", type=int, default=300,
                   help="episodes sampled from each snapshot of a run")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("compare", help="group runs or records by protocol, up to relabelling")
    p.add_argument("paths", nargs="+", metavar="PATH", type=PathArg("input", "run"),
                   help="run directories, checkpoints or episodes .npz of one game")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=seed_value, default=0)
    p.add_argument("--agents", choices=("match", "same", "pool"), default="match",
                   help="pair the senders of two runs to agree best (match), by index "
                        "(same), or pool them (shared parameters)")
    p.add_argument("--threshold", type=float, default=0.5,
                   help="kappa from which two protocols count as the same")
    p.add_argument("--json", action="store_true", help="also print every comparison as JSON")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("crossplay", help="the senders of each run with the receivers of each "
                                         "other, raw and after relabelling the words")
    p.add_argument("runs", nargs="+", metavar="RUN", type=PathArg("input", "run"),
                   help="run directories, population or sweep directories (every run in "
                        "them) or checkpoints, of one game")
    p.add_argument("--episodes", type=int, default=1000,
                   help="greedy held-out episodes every pair plays")
    p.add_argument("--seed", type=seed_value, default=0)
    p.add_argument("--compatible", type=float, default=0.9,
                   help="the fraction of self-play that relabelled cross-play must reach "
                        "both ways for two runs to count as compatible")
    p.add_argument("--plot", metavar="FILE.png", type=PathArg("output", "file"),
                   help="also draw both matrices as heatmaps")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --plot file")
    p.add_argument("--json", action="store_true", help="also print the result as JSON")
    p.set_defaults(func=cmd_crossplay)

    p = sub.add_parser("teach", help="freeze each run's senders and train fresh receivers "
                                     "on them, beside a shuffled and a silent baseline")
    p.add_argument("runs", nargs="+", metavar="RUN", type=PathArg("input", "run"),
                   help="run directories, population or sweep directories (every run in "
                        "them) or checkpoints, of one game, learning rule and network")
    p.add_argument("--epochs", type=int, required=True,
                   help="epochs of the fresh receivers' training")
    p.add_argument("--eval-every", type=int, default=None,
                   help="epochs between greedy evaluations (default: epochs / 20)")
    p.add_argument("--episodes", type=int, default=500,
                   help="held-out episodes per evaluation (the run's own evaluation's)")
    p.add_argument("--seed", type=seed_value, default=0,
                   help="the fresh receivers' weights and episodes (run k: seed + k)")
    p.add_argument("--conditions", default="protocol,shuffled,nocomm",
                   help="what the fresh receivers hear, comma-separated: protocol (the "
                        "run's words), shuffled (permuted per episode), nocomm (nothing)")
    p.add_argument("--csv", metavar="FILE.csv", type=PathArg("output", "file"),
                   help="also write the learning curves")
    p.add_argument("--plot", metavar="FILE.png", type=PathArg("output", "file"),
                   help="also draw the learning curves")
    p.add_argument("--overwrite", action="store_true",
                   help="replace existing --csv and --plot files")
    p.add_argument("--json", action="store_true", help="also print the result as JSON")
    p.set_defaults(func=cmd_teach)

    p = sub.add_parser("timeline", help="when a run's protocol formed and whether it stayed "
                                        "(its --snapshot-every snapshots)")
    p.add_argument("run", metavar="RUN", type=PathArg("input", "run"),
                   help="a run directory trained with --snapshot-every N")
    p.add_argument("--episodes", type=int, default=500,
                   help="greedy held-out episodes sampled from each snapshot")
    p.add_argument("--seed", type=seed_value, default=0)
    p.add_argument("--plot", metavar="FILE.png", type=PathArg("output", "file"),
                   help="the three panels: learning curve, metrics, agreement with the final")
    p.add_argument("--json", metavar="FILE", type=PathArg("output", "file"),
                   help="every snapshot's metrics, the thresholds and the epochs")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.set_defaults(func=cmd_timeline)

    p = sub.add_parser("demo", help="train switch n=3 with DIAL, then open its protocol up")
    p.add_argument("--out", default="demo_run", metavar="DIR", type=PathArg("output", "run"))
    p.add_argument("--epochs", type=int, default=600)
    p.add_argument("--seed", type=seed_value, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--overwrite", action="store_true", help="replace an earlier demo in DIR")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:  # the parser lists the registered games: a broken PROTOCOLSCOPE_GAMES fails here
        parser = build_parser()
    except ProtocolscopeError as err:
        if "--debug" in (sys.argv[1:] if argv is None else argv):
            raise
        print(f"protocolscope: error: {err}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except ProtocolscopeError as err:
        if args.debug:
            raise
        print(f"protocolscope: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a write that no ProtocolscopeError caught: still one line
        if args.debug:
            raise
        where = f"{err.filename}: " if err.filename else ""
        print(f"protocolscope: error: {where}{err.strerror or err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("protocolscope: interrupted", file=sys.stderr)
        return 130
    except Interrupted as stop:  # a stop signal before or after training: nothing to save
        print(f"protocolscope: {stopped_message(stop.signum, 'nothing to checkpoint')}",
              file=sys.stderr)
        return 128 + stop.signum


if __name__ == "__main__":
    sys.exit(main())
