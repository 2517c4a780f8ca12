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
import types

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

#: inductor's options for the compiled programs (``torch.compile(options=...)``).  The
#: C++ wrapper calls the kernels from C++ instead of generated Python: 1.05x the epoch's
#: speed at S = 1 on Switch and Multi-Step, 1.01x / 1.03x at S = 8, quiet 2-core AMD EPYC
#: (``analysis/bench/compiled_levers.py``; docs/performance.md, "Levers tried")
INDUCTOR_OPTIONS: dict = {"cpp_wrapper": True}

#: dynamo's recompile limit while the optimiser's step runs: torch.optim's step breaks the
#: graph on purpose, so its own frame (``Optimizer.step``'s wrapper, one code object for
#: every learner) is cached apart, and the ninth learner of a process (a sweep worker's
#: ninth population) fell back to an eager step at the default limit of 8
STEP_RECOMPILE_LIMIT = 256


class _NoShimNotice(logging.Filter):
    """Drops inductor's notice that an operation without a C++ shim (the embedding-bag
    backward, ``_foreach_norm``) goes through its proxy executor under the C++ wrapper:
    said once per kernel and compile, about nothing the user can change."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "missing a c-shim implementation" not in record.getMessage()


def _copy_generator(g: torch.Generator) -> torch.Generator:
    copy = torch.Generator(device=g.device)
    copy.set_state(g.get_state())
    return copy


def _require_compilable(game, backend: str) -> None:
    python_env = hasattr(game, "env") or (game.name in UNCOMPILABLE_GAMES
                                          and getattr(game, "engine", None) != "torch")
    require(not python_env,
            f"--compile: game {game.name!r} steps a Python environment, which cannot be "
            "compiled; train it without --compile")
    if backend == "inductor":
        require(any(shutil.which(c) for c in (os.environ.get("CXX", "g++"), "g++",
                                              "clang++", "c++")),
                "--compile: no C++ compiler found (g++, clang++ or $CXX), which "
                "torch.compile's CPU code needs; install one or train without --compile")


def _own_code(fn):
    """``fn`` (a function or bound method) with a code object of its own.

    Dynamo keeps its compiled graphs per code object, at most 8 (its recompile limit); so
    a process that compiles a ninth learner of the same method (a sweep worker's ninth
    population, ``analysis/bench/grid_estimate.py --compile``) failed with
    ``FailOnRecompileLimitHit``, and a second learner's failed guards made torch 2.13
    raise KeyError while it worked out why
    (``recompilation_reason_for_no_tensor_aliasing_guard``).  A copy of the code is a
    cache of its own, so each learner compiles its own graphs."""
    func = getattr(fn, "__func__", fn)
    code = func.__code__.replace(co_name=f"{func.__code__.co_name}_{id(fn)}")
    copy = types.FunctionType(code, func.__globals__, code.co_name, func.__defaults__,
                              func.__closure__)
    copy.__kwdefaults__ = func.__kwdefaults__
    return types.MethodType(copy, fn.__self__) if hasattr(fn, "__self__") else copy


def _refusal(game, error: Exception) -> ProtocolscopeError:
    first = str(error).strip().splitlines()[0] if str(error).strip() else type(error)
    return ProtocolscopeError(f"--compile: the epoch of game {game.name!r} cannot be compiled "
                              f"as one graph ({first}); train it without --compile")


class CompiledSteps:
    """The compiled optimiser step, and compiled loss functions, of an algorithm that takes
    several steps an epoch (``own_updates``: PPO).

    Its epoch cannot be one program (the minibatches' order is drawn between the steps,
    and each step changes the weights the next replays with), so the pieces are compiled:
    :meth:`function` compiles a loss the algorithm computes over recorded episodes (PPO's
    minibatch replay: forward and backward as one graph each), :meth:`update` runs the
    backward and the compiled clip-and-step.  The collection of the episodes, one forward
    pass without gradients, stays eager.  ``backend`` and ``options`` as
    :class:`CompiledEpoch`.
    """

    def __init__(self, learner, backend: str | None = None,
                 options: dict | None = None) -> None:
        backend = backend or BACKEND
        options = dict(INDUCTOR_OPTIONS if options is None else options)
        _require_compilable(learner.game, backend)
        self.learner, self.backend = learner, backend
        self._extra = {"options": options} if options and backend == "inductor" else {}
        self._step = torch.compile(_own_code(self._clip_and_step), backend=backend,
                                   dynamic=False, **self._extra)
        self._functions: dict = {}
        # torch.optim wraps its step in a profiler record_function, which dynamo drops with
        # a warning on every run's first compiled step ("Profiler record function ... will
        # be ignored"); the profile label is all that is lost, so the warning says nothing
        logging.getLogger("torch._dynamo.variables.ctx_manager").setLevel(logging.ERROR)
        ir_log = logging.getLogger("torch._inductor.ir")
        if not any(isinstance(f, _NoShimNotice) for f in ir_log.filters):
            ir_log.addFilter(_NoShimNotice())

    def function(self, fn):
        """``fn`` compiled (whole graph, static shapes), once per function."""
        key = getattr(fn, "__qualname__", repr(fn))
        if key not in self._functions:
            compiled = torch.compile(_own_code(fn), backend=self.backend, fullgraph=True,
                                     dynamic=False, **self._extra)
            self._functions[key] = lambda *args: self._call(compiled, *args)
        return self._functions[key]

    def _call(self, compiled, *args):
        try:
            return compiled(*args)
        except torch._dynamo.exc.TorchDynamoException as error:  # a game's Python
            raise _refusal(self.learner.game, error) from error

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
        with torch._dynamo.config.patch(recompile_limit=STEP_RECOMPILE_LIMIT):
            self._step()


class CompiledEpoch(CompiledSteps):
    """A :class:`~protocolscope.training.learner.Learner`'s epoch, compiled (module docstring).

    ``backend`` is ``torch.compile``'s (default :data:`BACKEND`): ``"inductor"`` (C++
    kernels, what training uses), or ``"aot_eager"`` / ``"eager"`` (the same capture
    without code generation: the cheap check that the epoch is one graph).
    """

    def __init__(self, learner, backend: str | None = None,
                 options: dict | None = None) -> None:
        super().__init__(learner, backend, options)
        self.plan: list | None = None  # each run's draws: (kind, shape, dtype)
        self._forward = torch.compile(_own_code(self._epoch), backend=self.backend,
                                      fullgraph=True, dynamic=False, **self._extra)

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
            raise _refusal(learner.game, error) from error


def compile_learner(learner, backend: str | None = None, options: dict | None = None
                    ) -> CompiledSteps:
    """What ``TrainConfig.compile`` compiles of ``learner``: its whole epoch
    (:class:`CompiledEpoch`), or for an algorithm that takes several steps an epoch
    (``own_updates``) its steps and losses (:class:`CompiledSteps`)."""
    if getattr(learner.algorithm, "own_updates", False):
        return CompiledSteps(learner, backend, options)
    return CompiledEpoch(learner, backend, options)
