"""One typed configuration per training run; every field has a CLI flag."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

from protocolscope.errors import ProtocolscopeError, require
from protocolscope.games import GAMES, Game, make_game

METHODS = ("dial", "rial", "nocomm")
NS_INITS = ("independent", "copy")
#: sigma used when a config leaves it unset: the paper uses 0.5 on multi-step MNIST
DEFAULT_SIGMA = {"multi-step": 0.5}


#: one line per TrainConfig field, for ``protocolscope train --help``
FIELD_HELP = {
    "n_agents": "number of agents (switch; default 3)",
    "n_steps": "steps per episode (default: the game's, e.g. 4n-6 for switch)",
    "message_bits": "bits per message (MNIST games; default 1)",
    "mnist_dir": "directory of MNIST IDX files (default: the embedded 5,000 digits)",
    "epochs": "training epochs; one epoch is one batch of parallel episodes",
    "batch_size": "parallel episodes per epoch (B)",
    "hidden": "hidden size of every C-Net layer",
    "sigma": "std of the DRU noise during training (default 2; 0.5 on multi-step)",
    "threshold": "execution-time DRU threshold on m (the paper: 0)",
    "epsilon": "epsilon of the epsilon-greedy policy",
    "gamma": "discount factor",
    "lr": "RMSProp learning rate",
    "momentum": "RMSProp momentum (0 as the original code; the paper says 0.95)",
    "rms_alpha": "RMSProp smoothing constant",
    "rms_eps": "RMSProp epsilon",
    "grad_clip": "clip the gradient's global L2 norm to this (0: off)",
    "target_update": "epochs between target network resets",
    "eval_every": "epochs between greedy test evaluations",
    "eval_episodes": "episodes per test evaluation",
    "seed": "seed of initialisation, episodes, exploration and channel noise",
    "threads": "torch intra-op threads",
    "ns_init": "with --no-sharing: 'independent' draws each agent's initial weights, "
               "'copy' starts all agents from one draw (the original code)",
}


@dataclass
class TrainConfig:
    """Everything that defines a training run (the paper's defaults)."""

    game: str = "switch"
    method: str = "dial"
    share_parameters: bool = True
    ns_init: str = "independent"  # -NS only: "copy" starts every agent from one network
    # game options (None: the game's default)
    n_agents: int | None = None
    n_steps: int | None = None
    message_bits: int | None = None
    mnist_dir: str | None = None
    # learning
    epochs: int = 5000
    batch_size: int = 32
    hidden: int = 128
    sigma: float | None = None  # None: 2.0, or 0.5 on multi-step
    threshold: float = 0.0  # execution-time DRU threshold on m
    epsilon: float = 0.05
    gamma: float = 1.0
    lr: float = 5e-4
    momentum: float = 0.0  # RMSProp momentum; the paper says 0.95, its code used 0 (docs)
    rms_alpha: float = 0.99
    rms_eps: float = 1e-8
    grad_clip: float = 10.0  # max global L2 norm of the gradient (0: off)
    target_update: int = 100  # epochs between target network resets
    # evaluation and bookkeeping
    eval_every: int = 100
    eval_episodes: int = 1000
    seed: int = 0
    threads: int = 1

    def __post_init__(self) -> None:
        if self.sigma is None:
            self.sigma = DEFAULT_SIGMA.get(self.game, 2.0)
        self.validate()

    def validate(self) -> None:
        require(self.game in GAMES, f"unknown game {self.game!r}; choose one of {', '.join(GAMES)}")
        require(self.method in METHODS,
                f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        for name in ("epochs", "batch_size", "hidden", "target_update", "eval_every",
                     "eval_episodes", "threads"):
            value = getattr(self, name)
            require(isinstance(value, int) and not isinstance(value, bool) and value > 0,
                    f"{name} must be a positive integer, got {value!r}")
        require(self.sigma >= 0, f"sigma must be >= 0, got {self.sigma!r}")
        require(0 <= self.epsilon <= 1, f"epsilon must be in [0, 1], got {self.epsilon!r}")
        require(0 <= self.gamma <= 1, f"gamma must be in [0, 1], got {self.gamma!r}")
        require(self.lr > 0, f"lr must be > 0, got {self.lr!r}")
        require(0 <= self.momentum < 1, f"momentum must be in [0, 1), got {self.momentum!r}")
        require(self.grad_clip >= 0, f"grad_clip must be >= 0, got {self.grad_clip!r}")
        require(self.ns_init in NS_INITS,
                f"unknown ns_init {self.ns_init!r}; choose one of {', '.join(NS_INITS)}")
        require(self.ns_init == "independent" or not self.share_parameters,
                f"ns_init {self.ns_init!r} needs --no-sharing (shared agents have one network)")
        if self.method == "rial":
            bits = self.message_bits or 1
            require(bits <= 8,
                    f"rial needs 2**message_bits Q-values: message_bits <= 8, got {bits}")
        self.make_game()  # validates the game options

    def game_options(self) -> dict[str, Any]:
        """The options of :func:`make_game` that this config sets."""
        known = {spec.name for spec in GAMES[self.game].options}
        options = {
            "n_agents": self.n_agents,
            "n_steps": self.n_steps,
            "message_bits": self.message_bits,
            "mnist_dir": self.mnist_dir,
        }
        given = {k: v for k, v in options.items() if v is not None}
        unknown = sorted(set(given) - known)
        if unknown:
            raise ProtocolscopeError(f"game {self.game!r} has no option {unknown[0]!r}")
        return given

    def make_game(self) -> Game:
        return make_game(self.game, **self.game_options())

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - fields)
        require(not unknown, f"unknown config key {unknown[0]!r}" if unknown else "")
        return cls(**data)
