"""Teaching a fresh listener: how easy is a run's protocol to learn? (docs/teaching.md)

A run's senders are frozen and freshly initialised receivers learn to act on what they
send, with the run's own learning rule (its algorithm, channel, exploration and
optimiser: the conditions its own receivers learned under).  Every agent's messages come
from the frozen network, every agent's actions from the fresh one, so the same split
works for games with roles (Lewis, MPE speaker-listener) and for games whose agents all
send and receive (the switch riddle, the MNIST games).

Beside the protocol, two baselines train the same fresh receivers on the same episodes
from the same initial weights (each condition is a member of one population):

* ``"shuffled"``: the same messages, their meaning destroyed by a random permutation of
  the ``2**bits`` words, drawn per episode and fixed within it (the receivers can still
  tell two words of one episode apart, not what either means);
* ``"nocomm"``: nothing heard (every message replaced by zeros).

Evaluations are greedy, on the run's own held-out evaluation episodes, so a taught
listener's score is comparable with the run's own (its self-play on the same episodes);
``epochs_to(0.9)`` is when the taught listener first reaches 90 % of it.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from protocolscope.analysis.readable import Readable, plain, text_table
from protocolscope.config import TrainConfig
from protocolscope.errors import require
from protocolscope.model.device import generator
from protocolscope.model.population import stack_networks
from protocolscope.runs.storage import git_revision
from protocolscope.training.learner import Learner
from protocolscope.training.loop import EVAL_SEED_OFFSET, evaluate_members
from protocolscope.version import __version__

#: what the fresh receivers hear: the frozen senders' words, the words permuted per
#: episode, nothing
CONDITIONS = ("protocol", "shuffled", "nocomm")
#: the word permutations' generator is the teaching seed's, tagged so that it never
#: replays an episode stream
_SHUFFLE_STREAM = 0x7EAC4
#: config fields that say how long, where and how often a run trained, not what it learned
_BOOKKEEPING = ("seed", "epochs", "compile", "init_from", "init_grow", "eval_every",
                "eval_episodes", "valid_episodes", "threads", "device")


# ------------------------------------------------------------------ the two networks


class _Stepper:
    """One rollout of a :class:`Taught` network: the fresh network's action scores (and
    any outputs after its message head, a value baseline), the frozen one's messages;
    each keeps its own memory."""

    def __init__(self, student: Any, teacher: Any, width: int) -> None:
        self.student, self.teacher, self.width = student.stepper(), teacher.stepper(), width

    def task_gates(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        with torch.no_grad():
            frozen = self.teacher.task_gates(obs)
        return self.student.task_gates(obs), frozen

    def __call__(self, obs: Tensor, heard: Tensor, prev_action: Tensor, state: Any,
                 prev_message: Tensor | None, task: Any, step: int = 0) -> tuple:
        h_s, h_t = (None, None) if state is None else state
        t_s, t_t = (None, None) if task is None else task
        q, m_s, h_s = self.student(obs, heard, prev_action, h_s, prev_message, t_s, step=step)
        with torch.no_grad():
            _, m_t, h_t = self.teacher(obs, heard.detach(), prev_action, h_t, prev_message,
                                       t_t, step=step)
        m = torch.cat([m_t[..., :self.width], m_s[..., self.width:]], dim=-1)
        return q, m, (h_s, h_t)


class Taught(nn.Module):
    """A fresh (population) C-Net ``student`` whose messages are replaced by those of the
    frozen C-Net ``teacher`` (same spec and population).

    Only the student is a submodule: its parameters are what an optimiser sees, its
    state is what ``state_dict`` holds and a target network copies, and ``train()`` /
    ``eval()`` switch its mode alone.  The teacher stays in eval mode (batch norm on its
    running statistics, as at execution) and takes no gradient.
    """

    def __init__(self, student: nn.Module, teacher: nn.Module) -> None:
        super().__init__()
        require(student.spec == teacher.spec,
                "the fresh receivers need the frozen senders' network shape")
        self.student = student
        frozen = teacher.eval().requires_grad_(False)
        object.__setattr__(self, "teacher", frozen)  # not a submodule (class docstring)

    @property
    def spec(self) -> Any:
        return self.student.spec

    def train(self, mode: bool = True) -> Taught:
        self.training = mode
        self.student.train(mode)
        return self

    def set_bn_eval(self, mode: str) -> Taught:
        self.student.set_bn_eval(mode)
        return self

    def stepper(self) -> _Stepper:
        return _Stepper(self.student, self.teacher, self.spec.message_outputs)

    def central_value(self, features: Tensor) -> Tensor:
        """The fresh network's centralised critic (MAPPO runs)."""
        return self.student.central_value(features)


# ------------------------------------------------------------- what the receivers hear


def _words(bits: Tensor) -> Tensor:
    shifts = torch.arange(bits.shape[-1], device=bits.device)
    return ((bits > 0.5).long() << shifts).sum(-1)


def _bits(words: Tensor, n_bits: int) -> Tensor:
    shifts = torch.arange(n_bits, device=words.device)
    return ((words.unsqueeze(-1) >> shifts) & 1).bool()


class Lesson:
    """A game, unchanged but for what is heard: member k of a population (rows
    member-major) hears under ``conditions[k]`` (:data:`CONDITIONS`).

    ``"shuffled"`` maps each sent word w of episode b to ``perm_b[w]``, a permutation drawn
    when the episode starts from member k's own stream (seeded by ``seeds[k]``).  A sent
    bit becomes ``1 - bit`` where the new word's digit differs, so hard words are permuted
    exactly and DIAL's real-valued training messages keep their distance from the
    threshold.
    """

    def __init__(self, game: Any, conditions: Sequence[str], seeds: Sequence[int]) -> None:
        require(len(seeds) == len(conditions), "one seed per member")
        for c in conditions:
            require(c in CONDITIONS, f"unknown condition {c!r}; choose from "
                                     f"{', '.join(CONDITIONS)}")
        self._game = game
        codes = torch.tensor([CONDITIONS.index(c) for c in conditions])
        self._shuffled, self._silent = codes == 1, codes == 2
        # one stream per member: a member's permutations do not depend on the others
        self._perms = [torch.Generator().manual_seed(s ^ _SHUFFLE_STREAM) for s in seeds]

    def __getattr__(self, name: str) -> Any:
        return getattr(self._game, name)

    def _rows(self, flags: Tensor, rows: int) -> Tensor:
        return flags.repeat_interleave(rows // flags.numel()).view(-1, 1, 1)

    def receive(self, batch: Any, t: int, sent: Tensor | None) -> Tensor:
        if sent is None:
            return self._game.receive(batch, t, sent)
        rows, bits = sent.shape[0], sent.shape[-1]
        if bool(self._shuffled.any()):
            if "lesson_word_map" not in batch.state:  # each episode's permutation
                per, words = rows // len(self._perms), 2**bits
                keys = [torch.rand(per, words, generator=g) if shuffled
                        else torch.arange(words).expand(per, words).float()
                        for g, shuffled in zip(self._perms, self._shuffled.tolist(),
                                               strict=True)]
                batch.state["lesson_word_map"] = torch.cat(keys).argsort(-1)
            perm = batch.state["lesson_word_map"]
            words = _words(sent)
            mapped = perm.gather(1, words.view(rows, -1)).view_as(words)
            flip = _bits(mapped, bits) != _bits(words, bits)
            shuffled = torch.where(flip, 1 - sent, sent)
            sent = torch.where(self._rows(self._shuffled, rows), shuffled, sent)
        if bool(self._silent.any()):
            sent = torch.where(self._rows(self._silent, rows), torch.zeros_like(sent), sent)
        return self._game.receive(batch, t, sent)


# --------------------------------------------------------------------------- results


@dataclasses.dataclass(frozen=True)
class Teaching(Readable):
    """Fresh receivers taught by frozen senders: ``curves[k, c, e]`` is the greedy
    normalised reward of run k's senders with the receivers trained under condition c,
    after ``epochs[e]`` epochs; ``own[k]`` is run k's self-play on the same episodes."""

    names: tuple[str, ...]
    conditions: tuple[str, ...]
    epochs: np.ndarray
    curves: np.ndarray
    own: np.ndarray
    method: str
    episodes: int
    seed: int
    #: the package version, git revision and the runs' checkpoints and epochs
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    def epochs_to(self, fraction: float = 0.9) -> np.ndarray:
        """(K, C) the first evaluation epoch at which the taught receivers reach
        ``fraction`` of their run's own score (NaN: never within the budget)."""
        reached = self.curves >= fraction * self.own[:, None, None]
        first = np.where(reached.any(-1), reached.argmax(-1), -1)
        return np.where(first >= 0, self.epochs[np.maximum(first, 0)], np.nan)

    @property
    def final(self) -> np.ndarray:
        """(K, C) the last evaluation."""
        return self.curves[..., -1]

    def as_table(self) -> tuple[list[str], list[list[Any]]]:
        to = self.epochs_to(0.9)
        rows = [[name, cond, float(self.own[k]), float(self.final[k, c]),
                 float(self.curves[k, c].max()), None if np.isnan(to[k, c]) else int(to[k, c])]
                for k, name in enumerate(self.names)
                for c, cond in enumerate(self.conditions)]
        return ["run", "receivers hear", "own", "final", "best", "epochs to 0.9 x own"], rows

    def to_text(self) -> str:
        columns, rows = self.as_table()
        title = (f"Teaching fresh receivers ({self.method}; {int(self.epochs[-1])} epochs, "
                 f"greedy on {self.episodes} held-out episodes)")
        parts = [text_table(columns, rows, title)]
        to = self.epochs_to(0.9)
        for c, cond in enumerate(self.conditions):
            reached = int(np.sum(~np.isnan(to[:, c])))
            line = (f"{cond}: final {self.final[:, c].mean():.3f} on average; "
                    f"{reached} of {len(self.names)} reach 0.9 x own")
            if reached:
                line += f" (median epoch {np.nanmedian(to[:, c]):g})"
            parts.append(line)
        return "\n".join([parts[0], "", *parts[1:]])

    def to_csv(self) -> str:
        """The curves as CSV text: run, condition, epoch, normalised_reward, own."""
        lines = ["run,condition,epoch,normalised_reward,own"]
        for k, name in enumerate(self.names):
            for c, cond in enumerate(self.conditions):
                lines += [f"{name},{cond},{int(e)},{v:.6g},{self.own[k]:.6g}"
                          for e, v in zip(self.epochs, self.curves[k, c], strict=True)]
        return "\n".join(lines) + "\n"

    def to_dict(self) -> dict[str, Any]:
        out = super().to_dict()
        out["epochs_to_0.9"] = self.epochs_to(0.9)
        return plain(out)

    def plot(self) -> Any:
        """One panel per run: each condition's curve, and 0.9 x the run's own score."""
        from matplotlib.figure import Figure

        k = len(self.names)
        cols = min(k, 4)
        rows = -(-k // cols)
        fig = Figure(figsize=(3.6 * cols, 2.8 * rows))
        for i, name in enumerate(self.names):
            ax = fig.add_subplot(rows, cols, i + 1)
            for c, cond in enumerate(self.conditions):
                ax.plot(self.epochs, self.curves[i, c], label=cond)
            ax.axhline(0.9 * self.own[i], color="k", ls="--", lw=0.8, label="0.9 x own")
            ax.set_title(name, fontsize=9)
            ax.set_xlabel("epochs")
            ax.set_ylabel("normalised reward")
            if i == 0:
                ax.legend(fontsize=7)
        fig.tight_layout()
        return fig



# ----------------------------------------------------------------------------- teach


def _student_config(config: TrainConfig, epochs: int) -> TrainConfig:
    return dataclasses.replace(config, seed=0, epochs=epochs, compile=False, init_from=None,
                               init_grow=False)


def _check_teachers(checkpoints: Sequence[Any], names: Sequence[str]) -> None:
    """One game, one learning rule, one network: the runs may differ only in bookkeeping
    (:data:`_BOOKKEEPING`)."""
    first = checkpoints[0].config
    require(first.method != "nocomm", f"{names[0]} is a NoComm run: it sends nothing to teach")
    base = {k: v for k, v in first.to_dict().items() if k not in _BOOKKEEPING}
    for ckpt, name in zip(checkpoints[1:], names[1:], strict=True):
        other = {k: v for k, v in ckpt.config.to_dict().items() if k not in _BOOKKEEPING}
        differ = sorted(k for k in base.keys() | other.keys() if base.get(k) != other.get(k))
        require(not differ, f"runs taught side by side need one game, learning rule and "
                            f"network: {names[0]} and {name} differ in {', '.join(differ[:3])}")


def teach(checkpoints: Sequence[Any], epochs: int, *, names: Sequence[str] | None = None,
          conditions: Sequence[str] = CONDITIONS, eval_every: int | None = None,
          episodes: int = 500, seed: int = 0) -> Teaching:
    """Freeze each run's senders and train fresh receivers on them (module docstring).

    Parameters
    ----------
    checkpoints : sequence of Checkpoint
        Runs of one game, learning rule and network (seeds may differ), not NoComm.
    epochs : int
        Epochs of the fresh receivers' training (the run's own batch size and rule).
    names : sequence of str, optional
        The runs' names (default ``run0``, ``run1``, ...).
    conditions : sequence of str
        What the fresh receivers hear (:data:`CONDITIONS`); every run is taught under
        each, side by side, as one population of ``len(checkpoints) * len(conditions)``.
    eval_every : int, optional
        Epochs between greedy evaluations (default: about 20 over the budget).
    episodes : int
        Held-out episodes per evaluation: those of each run's own evaluation.
    seed : int
        The fresh receivers' initial weights and episodes: run k's receivers start from
        ``seed + k`` under every condition, and play the same training episodes.

    Returns
    -------
    Teaching
    """
    require(isinstance(epochs, int) and epochs > 0, f"epochs must be a positive integer, "
                                                    f"got {epochs!r}")
    require(isinstance(episodes, int) and episodes > 0,
            f"episodes must be a positive integer, got {episodes!r}")
    require(len(checkpoints) > 0, "teach needs at least one run")
    conditions = tuple(conditions)
    require(conditions and len(set(conditions)) == len(conditions),
            f"conditions must be distinct and at least one, got {conditions!r}")
    names = tuple(names) if names is not None else tuple(f"run{k}" for k in
                                                         range(len(checkpoints)))
    require(len(names) == len(checkpoints), "one name per run")
    _check_teachers(checkpoints, names)
    eval_every = max(1, epochs // 20) if eval_every is None else eval_every
    require(isinstance(eval_every, int) and eval_every > 0,
            f"eval_every must be a positive integer, got {eval_every!r}")

    first = checkpoints[0]
    method, game = first.config.method, first.game
    k_runs, n_cond = len(checkpoints), len(conditions)
    eval_seeds = [c.config.seed + EVAL_SEED_OFFSET for c in checkpoints]
    teachers = [copy.deepcopy(c.net).eval() for c in checkpoints]
    with torch.inference_mode():
        own_net = stack_networks(teachers)
        own_scores = evaluate_members(own_net, first.config.make_dru(), game, method,
                                      episodes, eval_seeds, "test")
    own = np.array([r["normalised_reward"] for r in own_scores])

    members = [(k, c) for k in range(k_runs) for c in conditions]  # member-major
    base = _student_config(first.config, epochs)
    lesson = Lesson(game, [c for _, c in members], [seed + k for k, _ in members])
    learner = Learner([dataclasses.replace(base, seed=seed + k) for k, _ in members], lesson)
    frozen = stack_networks([copy.deepcopy(teachers[k]) for k, _ in members])
    learner.net = Taught(learner.net, frozen)
    learner.algorithm.setup(learner.net)  # the target network: of the fresh receivers
    gens = [generator(seed + k) for k, _ in members]
    member_seeds = [eval_seeds[k] for k, _ in members]

    torch.set_num_threads(first.config.threads)
    marks, scores = [], []
    for epoch in range(epochs):
        learner.train_epoch(gens, epoch)
        done = epoch + 1
        if done % eval_every == 0 or done == epochs:
            rows = evaluate_members(learner.net, learner.dru, lesson, method, episodes,
                                    member_seeds, "test")
            marks.append(done)
            scores.append([r["normalised_reward"] for r in rows])
    curves = np.array(scores).T.reshape(k_runs, n_cond, len(marks))
    meta = {"version": __version__, "git_revision": git_revision(),
            "runs": [{"checkpoint": str(c.path), "epoch": c.epoch} for c in checkpoints],
            "eval_every": eval_every}
    return Teaching(names=names, conditions=conditions, epochs=np.array(marks),
                    curves=curves, own=own, method=method, episodes=episodes, seed=seed,
                    meta=meta)
