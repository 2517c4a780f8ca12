"""The training epoch as one compiled program (``TrainConfig.compile``, ``--compile``).

:meth:`Learner.epoch_loss <protocolscope.training.learner.Learner.epoch_loss>` (the rollout over
T steps with the target network beside it, and the algorithm's loss) is handed to
``torch.compile`` whole, with ``fullgraph=True``: one forward graph, whose backward
AOTAutograd derives as one graph too; the gradient clipping and the optimiser step are
a second compiled program.  It is the eager epoch's code, not a copy of it.

A generator cannot be called inside the graph and keep eager's numbers, so the epoch's
randomness is drawn before it: the episodes (``Game.reset``, eagerly, as the rollout
starts them) and then every exploration and channel-noise draw, as tensors, from each
run's generator in the order the eager epoch draws them (a
:class:`~protocolscope.streams.Tape`).  The order and shapes of those draws are
recorded once, from one eager epoch on copies of the generators (its batch norm
statistics put back).  So a compiled run draws the same numbers as the eager run of
its seed, and differs from it only by the rounding of fused kernels
(docs/performance.md, "The compiled epoch", states the tolerance and the timings).
"""

from __future__ import annotations

import logging
import os
import shutil

import torch
from torch import Tensor

from protocolscope.algorithms.rollout import reset_batch
from protocolscope.errors import ProtocolscopeError, require
from protocolscope.games.base import GameBatch
from protocolscope.model.population import clip_per_member
from protocolscope.streams import Generators, Tape, draw_plan

#: the games whose steps are tensor code (a wrapped Python environment's are not)
UNCOMPILABLE_GAMES = ("mpe-reference", "mpe-speaker-listener")

#: ``torch.compile``'s backend for ``TrainConfig.compile``: "inductor" (C++ kernels);
#: the tests set "aot_eager" (the same capture and backward graph, no code generation)
BACKEND = "inductor"


def _copy_generator(g: torch.Generator) -> torch.Generator:
    copy = torch.Generator(device=g.device)
    copy.set_state(g.get_state())
    return copy


class CompiledEpoch:
    """A :class:`~protocolscope.training.learner.Learner`'s epoch, compiled (module docstring).

    ``backend`` is ``torch.compile``'s (default :data:`BACKEND`): ``"inductor"`` (C++
    kernels, what training uses), or ``"aot_eager"`` / ``"eager"`` (the same capture
    without code generation: the cheap check that the epoch is one graph).
    """

    def __init__(self, learner, backend: str | None = None) -> None:
        backend = backend or BACKEND
        game = learner.game
        require(not hasattr(game, "env") and game.name not in UNCOMPILABLE_GAMES,
                f"--compile: game {game.name!r} steps a Python environment, which cannot be "
                "compiled; train it without --compile")
        if backend == "inductor":
            require(any(shutil.which(c) for c in (os.environ.get("CXX", "g++"), "g++",
                                                  "clang++", "c++")),
                    "--compile: no C++ compiler found (g++, clang++ or $CXX), which "
                    "torch.compile's CPU code needs; install one or train without --compile")
        self.learner, self.backend = learner, backend
        self.plan: list | None = None  # each run's draws: (kind, shape, dtype)
        self._forward = torch.compile(self._epoch, backend=backend, fullgraph=True,
                                      dynamic=False)
        self._step = torch.compile(self._clip_and_step, backend=backend, dynamic=False)
        # torch.optim wraps its step in a profiler record_function, which dynamo drops with
        # a warning on every run's first compiled step ("Profiler record function ... will
        # be ignored"); the profile label is all that is lost, so the warning says nothing
        logging.getLogger("torch._dynamo.variables.ctx_manager").setLevel(logging.ERROR)

    # ------------------------------------------------------------------ forward
    def _epoch(self, done: Tensor, state: dict[str, Tensor], tapes: list[list[Tensor]]
               ) -> tuple[Tensor, Tensor, Tensor]:
        batch = GameBatch(size=done.shape[0], generator=None, done=done, state=state,
                          split="train")
        runs = [Tape(t) for t in tapes]
        return self.learner.epoch_loss(runs[0] if len(runs) == 1 else runs, batch)

    def _record(self, gens: list[torch.Generator]) -> list:
        """The draws one epoch makes after its episodes start, read off one eager epoch
        on copies of ``gens`` (no gradients; batch norm statistics restored)."""
        learner = self.learner
        copies = [_copy_generator(g) for g in gens]
        batch = reset_batch(learner.game, learner.config.batch_size,
                            copies[0] if len(copies) == 1 else copies)
        tapes = [Tape(record=g) for g in copies]
        nets = [learner.net] + ([learner.target] if learner.target is not None else [])
        buffers = [(b, b.clone()) for net in nets for b in net.buffers()]
        with torch.no_grad():
            learner.epoch_loss(tapes[0] if len(tapes) == 1 else tapes, batch)
        for b, saved in buffers:
            b.copy_(saved)
        require(all(t.plan == tapes[0].plan for t in tapes),
                "the runs of a population draw differently")
        return tapes[0].plan

    def forward(self, generators: Generators) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`Learner.epoch_loss` of this epoch, compiled: same draws, same order."""
        gens = [generators] if isinstance(generators, torch.Generator) else list(generators)
        if self.plan is None:
            self.plan = self._record(gens)
        learner = self.learner
        batch = reset_batch(learner.game, learner.config.batch_size,
                            gens[0] if len(gens) == 1 else gens)
        tapes = [draw_plan(self.plan, g) for g in gens]
        try:
            return self._forward(batch.done, batch.state, tapes)
        except torch._dynamo.exc.TorchDynamoException as error:  # a game's Python
            first = str(error).strip().splitlines()[0] if str(error).strip() else type(error)
            raise ProtocolscopeError(
                f"--compile: the epoch of game {learner.game.name!r} cannot be compiled as "
                f"one graph ({first}); train it without --compile") from error

    # ------------------------------------------------------------------- update
    def _clip_and_step(self) -> None:
        learner, cfg = self.learner, self.learner.config
        params = list(learner.net.parameters())
        if cfg.grad_clip > 0:
            clip_per_member(params, learner.size, cfg.grad_clip)
        if cfg.grad_clip_value > 0:
            torch.nn.utils.clip_grad_value_(params, cfg.grad_clip_value, foreach=True)
        learner.optimizer.step()

    def update(self, total: Tensor) -> None:
        """Backpropagate ``total`` (the compiled backward graph), clip, step (compiled):
        :func:`protocolscope.training.learner.apply_update`'s steps."""
        cfg = self.learner.config
        self.learner.optimizer.zero_grad(set_to_none=True)
        (total * cfg.loss_scale if cfg.loss_scale != 1 else total).backward()
        self._step()
