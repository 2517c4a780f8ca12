"""One typed configuration per training run; every field has a CLI flag."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

from protocolscope.algorithms import METHODS, algorithm_class, get_channel
from protocolscope.algorithms.dial import DRUChannel
from protocolscope.algorithms.qlearning import TD_LOSSES, QLearning
from protocolscope.errors import ProtocolscopeError, require
from protocolscope.games import Game, game_class, make_game
from protocolscope.model.device import check_device_name
from protocolscope.model.dru import DRU, EXECUTIONS

NS_INITS = ("independent", "copy")
OPTIMIZERS = ("rmsprop", "graves", "adam")
BN_EVALS = ("running", "batch")
TARGET_MESSAGES = ("online", "own")
TARGET_BNS = ("batch", "initial")
#: the largest float a TrainConfig field may hold: the networks and optimisers are float32
FLOAT32_MAX = 3.4028234663852886e38
#: the TrainConfig fields that a field's value must be one of (a CLI ``choices=``)
CHOICES = {"method": METHODS, "ns_init": NS_INITS, "optimizer": OPTIMIZERS,
           "bn_eval": BN_EVALS, "target_messages": TARGET_MESSAGES,
           "target_bn": TARGET_BNS, "bn_gamma_init": ("one", "uniform"),
           "bn_stats": ("pooled", "per-agent"), "receiver_layout": ("slot", "full"),
           "gru": ("pytorch", "torch7"), "rial_receiver": ("bits", "one-hot"),
           "first_actions": ("zero", "all"), "test_channel": EXECUTIONS,
           "td_loss": TD_LOSSES, "critic": ("local", "central")}
#: preset fields that only some games take: a preset sets them where the game does
#: (the original's Switch model read one message slot and had no pixels)
GAME_FIELDS = ("pixel_scale", "first_actions", "receiver_layout")

#: the original code's final release as a whole (iassael/learning-to-communicate at
#: 09a60e8 / 6416add): plain RMSProp, as its model files call optim.rmsprop
_FINAL_RELEASE: dict[str, Any] = {
    "optimizer": "rmsprop",
    "bn_eval": "batch",
    "message_relu": True,
    "input_bn": True,
    "target_messages": "own",
    "rial_avg_q": True,
    "grad_clip": 0.0,
    "grad_clip_value": 10.0,
    "loss_scale": 0.5,
    "threshold": 0.5,
    "target_bn": "initial",
    "pixel_scale": 255.0,
    "bn_gamma_init": "uniform",
    "bn_stats": "per-agent",
    "receiver_layout": "full",
    "gru": "torch7",
    "rial_receiver": "one-hot",
    "first_actions": "all",
}

#: Named combinations of fields (``--preset``; explicit fields win).  "paper" is the
#: paper's text, with "RMSProp with momentum 0.95" read as Graves' RMSProp with decay
#: 0.95; "original" is the original code's final release as a whole, "first-release"
#: its first public commit (Graves' RMSProp, a 1-bit receiver without a logistic, a
#: test channel never discretised).  Where each setting comes from, and why none is
#: the default: docs/learners.md.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"optimizer": "graves"},
    "original": _FINAL_RELEASE,
    "first-release": {**_FINAL_RELEASE, "optimizer": "graves", "message_logistic": False,
                      "test_channel": "continuous"},
}
#: sigma used when a config leaves it unset: the paper uses 0.5 on multi-step MNIST
DEFAULT_SIGMA = {"multi-step": 0.5}


#: the argument groups of ``protocolscope train --help``, each with its settings in order
#: (every setting of :func:`config_fields` in exactly one; "output" also holds the run
#: options, :class:`~protocolscope.training.runoptions.RunOptions`)
FIELD_GROUPS: dict[str, tuple[str, ...]] = {
    "game": ("game", "n_agents", "n_steps", "message_bits", "mnist_dir", "game_params",
             "share_parameters", "ns_init"),
    "learning": ("method", "epochs", "batch_size", "hidden", "epsilon", "epsilon_start",
                 "epsilon_decay", "td_loss", "gamma", "lr", "momentum", "rms_alpha", "rms_eps",
                 "optimizer", "graves_decay", "graves_eps", "adam_eps", "grad_clip",
                 "target_update", "init_from", "init_grow", "gumbel_temperature", "entropy_coef",
                 "value_coef", "advantage_norm", "ppo_epochs", "ppo_minibatches", "ppo_clip",
                 "gae_lambda", "critic"),
    "channel": ("sigma", "threshold", "sigma_start", "sigma_ramp"),
    "original code's differences (--preset original sets them; docs/learners.md)": (
        "bn_eval", "message_relu", "input_bn", "target_messages", "target_bn", "pixel_scale",
        "bn_gamma_init", "bn_stats", "receiver_layout", "gru", "rial_receiver",
        "message_logistic", "first_actions", "test_channel", "rial_avg_q", "grad_clip_value",
        "loss_scale"),
    "rewards": ("reward_scale",),
    "runtime": ("seed", "threads", "device", "compile"),
    "output": ("eval_every", "eval_episodes", "valid_episodes"),
}

#: one line per TrainConfig field, for ``protocolscope train --help``
FIELD_HELP = {
    "n_agents": "number of agents (switch; default 3)",
    "n_steps": "steps per episode (default: the game's, e.g. 4n-6 for switch)",
    "message_bits": "bits per message (MNIST games; default 1)",
    "mnist_dir": "directory of MNIST IDX files (default: the embedded 5,000 digits)",
    "game_params": "NAME=VALUE: an option of the game that has no flag of its own (lewis: "
                   "n_objects=8; VALUE is read as JSON, else as a string); repeatable",
    "epochs": "training epochs; one epoch is one batch of parallel episodes",
    "batch_size": "parallel episodes per epoch (B)",
    "hidden": "hidden size of every C-Net layer",
    "sigma": "std of the DRU noise during training (default 2; 0.5 on multi-step)",
    "threshold": "execution-time DRU threshold on m (the paper: 0)",
    "epsilon": "epsilon of the epsilon-greedy policy (after --epsilon-decay epochs)",
    "epsilon_start": "epsilon at epoch 0, decaying linearly to --epsilon over --epsilon-decay "
                     "epochs (default: --epsilon, no decay)",
    "epsilon_decay": "epochs over which epsilon falls linearly from --epsilon-start to "
                     "--epsilon (0: constant, the paper)",
    "sigma_start": "DIAL: DRU noise std at epoch 0, moving linearly to --sigma over "
                   "--sigma-ramp epochs (default: --sigma, constant)",
    "sigma_ramp": "epochs over which the DRU noise std moves linearly from --sigma-start to "
                  "--sigma (0: constant, the paper)",
    "reward_scale": "factor on the rewards the learner sees (TD targets, pg returns); "
                    "reported rewards stay the game's (1, the paper; the MPE games: 0.1)",
    "td_loss": "'squared' TD error (the paper) or 'huber': squared up to 1, linear "
               "beyond (DQN's error clipping)",
    "gamma": "discount factor",
    "lr": "the optimiser's learning rate",
    "momentum": "heavy-ball momentum of torch's RMSProp (0; the original code never used "
                "one: the paper's 'momentum 0.95' is --optimizer graves)",
    "rms_alpha": "RMSProp smoothing constant",
    "rms_eps": "RMSProp epsilon",
    "grad_clip": "clip the gradient's global L2 norm to this (0: off)",
    "grad_clip_value": "clamp every gradient element to +-this (0: off; the original: 10)",
    "optimizer": "'rmsprop' (torch's RMSprop), 'graves' (Graves 2013 RMSProp: centred, "
                 "eps inside the root; the original code's first release) or 'adam' "
                 "(torch's Adam, betas 0.9 / 0.999: what PPO is usually run with)",
    "graves_decay": "graves: decay of both running averages",
    "graves_eps": "graves: epsilon inside the square root",
    "adam_eps": "adam: epsilon (1e-5, CleanRL's and JaxMARL's PPO; torch's default is 1e-8)",
    "bn_eval": "batch norm at evaluation: 'running' statistics, or each evaluation "
               "batch's own statistics ('batch', as the original code)",
    "message_relu": "ReLU after the message layer, MsgNet = ReLU(Linear(BN(m))) (the original; "
                    "DIAL only there: RIAL with --rial-receiver one-hot has none)",
    "input_bn": "MNIST games: batch norm on the input pixels before the task MLP (the original)",
    "target_messages": "DIAL: the target network receives the online network's messages "
                       "('online') or its own, through its own DRU ('own', the original)",
    "target_bn": "the target network's batch norm: 'batch' (training mode, a lagged copy "
                 "of the online network) or 'initial' (eval mode on the initial statistics "
                 "0 / 1, synced parameters only: the original code)",
    "pixel_scale": "MNIST games: pixels in [0, pixel_scale] (1; the original: 255, raw bytes)",
    "bn_gamma_init": "every batch norm scale starts at 'one' (PyTorch) or 'uniform' in "
                     "[0, 1] (Torch7, the original)",
    "bn_stats": "shared agents' batch norm statistics: 'pooled' over all B*n rows, or "
                "'per-agent' over each agent's B rows (the original's per-agent copies)",
    "receiver_layout": "two-agent games: MsgNet reads one message 'slot', or the 'full' "
                       "n x bits channel with its own slot zeroed (the original)",
    "gru": "GRU cell: 'pytorch' r * (W h + b), or 'torch7' W (r * h) + b inside the "
           "candidate (the original's module/GRU.lua)",
    "rial_receiver": "RIAL's MsgNet: batch norm and Linear on the 'bits', or Linear on the "
                     "message's 'one-hot' with no batch norm and no ReLU (the original)",
    "message_logistic": "DIAL: the channel applies the logistic (off: m + noise reaches the "
                        "receiver, the original's first release)",
    "first_actions": "colour-digit: the steps before the last allow action 'zero' only, or "
                     "'all' actions, unrewarded (the original)",
    "test_channel": "DIAL at evaluation: 'discrete' (thresholded) or 'continuous' (the "
                    "noiseless training channel, the original's first release)",
    "rial_avg_q": "RIAL: both heads bootstrap on the mean of the two target maxima "
                  "(the original's model_avg_q)",
    "loss_scale": "factor on the TD loss (the original's 0.5 * delta^2: 0.5)",
    "target_update": "epochs between target network resets",
    "init_from": "start the network of every run (every member of a population) from this "
                 "checkpoint's weights, a network of the same shape (game, method, hidden, "
                 "sharing); the optimiser starts fresh, the target network as a copy; a "
                 "population's directory: each run from its member of the same seed "
                 "(DIR/seed-S/checkpoint.pt)",
    "init_grow": "with init_from: the checkpoint may be of the same game with fewer agents "
                 "or days (Switch n = 4 to start n = 5); the added agents' lookup rows are "
                 "this run's own, the added days' batch norm statistics the checkpoint's "
                 "last day's",
    "gumbel_temperature": "gumbel: temperature tau of the relaxed sample "
                          "softmax((logits + g) / tau) whose gradient the word gets",
    "entropy_coef": "pg, ppo: weight of the policies' entropy bonus",
    "value_coef": "pg, ppo: weight of the value baseline's squared error",
    "advantage_norm": "pg, ppo: standardise the advantages over each run's batch (pg) or "
                      "minibatch (ppo) to mean 0, std 1 (off: the textbook estimator, with "
                      "which pg stays at chance on Lewis 8 x 3 bits)",
    "ppo_epochs": "ppo: passes over each epoch's episodes",
    "ppo_minibatches": "ppo: minibatches of whole episodes per pass (one optimiser step "
                       "each)",
    "ppo_clip": "ppo: epsilon of the clipped ratio, clip(rho, 1 - eps, 1 + eps)",
    "gae_lambda": "ppo: lambda of the generalised advantage estimate",
    "critic": "ppo: each agent's value from its own history ('local'), or one value from "
              "every agent's features in training ('central': MAPPO; execution stays "
              "decentralised)",
    "eval_every": "epochs between greedy test evaluations",
    "eval_episodes": "episodes per test evaluation",
    "valid_episodes": "episodes per validation evaluation, which picks best.pt (default: "
                      "eval_episodes; 0: no validation and no best.pt)",
    "seed": "seed of initialisation, episodes, exploration and channel noise",
    "threads": "torch intra-op threads",
    "device": "cpu, cuda or cuda:N: where training, evaluation and sampling run "
              "(docs/performance.md); checkpoints always load on the CPU",
    "compile": "train each epoch as one compiled program (torch.compile; a C++ compiler "
               "needed): about 1.6x faster per epoch on Switch and Multi-Step, but the first "
               "epoch compiles for about a minute (seconds once inductor's cache holds the "
               "same shapes), so it pays only for runs of several thousand epochs; the PPO "
               "rules compile their replays and steps (docs/performance.md, 'The compiled "
               "epoch')",
    "ns_init": "with --no-sharing: 'independent' draws each agent's initial weights (the "
               "original code: util.lua's copyManyTimes resets every copy), 'copy' starts "
               "all agents from one draw (an identical start the original did not use)",
}


@dataclass
class OriginalCode:
    """The switches for where the original Lua code differs from the paper and from
    today's defaults (docs/learners.md, "The original code's settings"): each field's
    default is today's, ``--preset original`` sets them as the final release does.

    A :class:`TrainConfig` holds one as ``config.original`` and reads its fields as its
    own (``config.target_bn``); ``TrainConfig(target_bn="initial")`` sets them, and
    ``config.json`` keeps them flat, as it always has.
    """

    bn_eval: str = "running"
    message_relu: bool = False
    input_bn: bool = False
    target_messages: str = "online"
    target_bn: str = "batch"
    pixel_scale: float = 1.0
    bn_gamma_init: str = "one"
    bn_stats: str = "pooled"
    receiver_layout: str = "slot"
    gru: str = "pytorch"
    rial_receiver: str = "bits"
    message_logistic: bool = True
    first_actions: str = "zero"
    test_channel: str = "discrete"
    rial_avg_q: bool = False
    grad_clip_value: float = 0.0  # element-wise clamp after the norm clip (0: off)
    loss_scale: float = 1.0


#: the names of :class:`OriginalCode`'s fields
ORIGINAL_FIELDS = tuple(f.name for f in dataclasses.fields(OriginalCode))


@dataclass
class TrainConfig:
    """Everything that defines a training run (the paper's defaults): the core
    hyperparameters, and the original code's differences in :attr:`original`."""

    game: str = "switch"
    method: str = "dial"
    share_parameters: bool = True
    ns_init: str = "independent"  # -NS only: "copy" starts every agent from one draw
    # game options (None: the game's default)
    n_agents: int | None = None
    n_steps: int | None = None
    message_bits: int | None = None
    mnist_dir: str | None = None
    #: the game's other options, by name (a registered game's own: lewis's n_objects)
    game_params: dict[str, Any] = field(default_factory=dict)
    # learning
    epochs: int = 5000
    batch_size: int = 32
    hidden: int = 128
    sigma: float | None = None  # None: 2.0, or 0.5 on multi-step
    threshold: float = 0.0  # execution-time DRU threshold on m
    epsilon: float = 0.05
    epsilon_start: float | None = None  # None: epsilon (no decay)
    epsilon_decay: int = 0  # epochs of the linear decay from epsilon_start to epsilon
    sigma_start: float | None = None  # None: sigma (constant)
    sigma_ramp: int = 0  # epochs of the linear change from sigma_start to sigma
    reward_scale: float = 1.0
    td_loss: str = "squared"
    gamma: float = 1.0
    lr: float = 5e-4
    momentum: float = 0.0  # torch's heavy-ball term; the original code never had one
    rms_alpha: float = 0.99
    rms_eps: float = 1e-8
    optimizer: str = "rmsprop"  # or "graves" (protocolscope.training.optim.Graves), "adam"
    graves_decay: float = 0.95
    graves_eps: float = 0.01
    adam_eps: float = 1e-5
    grad_clip: float = 10.0  # max global L2 norm of the gradient (0: off)
    target_update: int = 100  # epochs between target network resets
    init_from: str | None = None  # a checkpoint whose network weights every run starts from
    init_grow: bool = False  # init_from may have fewer agents and days (a curriculum)
    #: where the original Lua code differs from the paper and today's defaults
    original: OriginalCode = field(default_factory=lambda: OriginalCode())
    # the other algorithms' options (docs/learners.md, "Algorithms")
    gumbel_temperature: float = 1.0
    entropy_coef: float = 0.01
    value_coef: float = 0.5
    advantage_norm: bool = True
    ppo_epochs: int = 4
    ppo_minibatches: int = 2
    ppo_clip: float = 0.2
    gae_lambda: float = 0.95
    critic: str = "local"
    # evaluation and bookkeeping
    eval_every: int = 100
    eval_episodes: int = 1000
    valid_episodes: int | None = None  # None: eval_episodes; 0: no validation, no best.pt
    seed: int = 0
    threads: int = 1
    device: str = "cpu"  # part of the config: a CUDA run draws from CUDA generators
    compile: bool = False  # train with the compiled epoch (protocolscope.training.compiled)

    def __getattr__(self, name: str) -> Any:
        # only reached when ``name`` is no attribute of its own: an OriginalCode field
        original = self.__dict__.get("original")
        if original is not None and name in ORIGINAL_FIELDS:
            return getattr(original, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __post_init__(self) -> None:
        if self.sigma is None:
            self.sigma = DEFAULT_SIGMA.get(self.game, 2.0)
        self.validate()

    def _check_numbers(self) -> None:
        """Every int and float field holds a finite number.

        Why first: NaN compares False with everything and infinity passes every lower
        bound, so ``sigma = inf`` would pass ``sigma >= 0`` below and ``lr = nan`` would be
        reported as "lr must be > 0"; and a config read from a checkpoint's JSON may hold
        a NaN or a string where a number belongs.  A float must also fit a float32
        (:data:`FLOAT32_MAX`): ``lr = 1e308`` made torch's optimiser raise an overflow.
        """
        for f in config_fields():
            kind = str(f.type).split(" | ")[0]
            value = getattr(self, f.name)
            if kind not in ("int", "float") or (value is None and "None" in str(f.type)):
                continue
            require(isinstance(value, (int, float)) and not isinstance(value, bool),
                    f"{f.name} must be a number, got {value!r}")
            require(isinstance(value, int) or math.isfinite(value),
                    f"{f.name} must be a finite number, got {value!r}")
            require(kind != "float" or abs(value) <= FLOAT32_MAX,
                    f"{f.name} must be at most {FLOAT32_MAX:.4g} in size (the networks "
                    f"compute in float32), got {value!r}")

    def validate(self) -> None:
        self._check_numbers()
        game_class(self.game)  # an unknown game: one line saying how to register one
        require(self.method in METHODS,
                f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        for name in ("epochs", "batch_size", "hidden", "target_update", "eval_every",
                     "eval_episodes", "threads"):
            value = getattr(self, name)
            require(isinstance(value, int) and not isinstance(value, bool) and value > 0,
                    f"{name} must be a positive integer, got {value!r}")
        require(self.valid_episodes is None or (
            isinstance(self.valid_episodes, int) and not isinstance(self.valid_episodes, bool)
            and self.valid_episodes >= 0),
            f"valid_episodes must be a non-negative integer, got {self.valid_episodes!r}")
        require(self.sigma >= 0, f"sigma must be >= 0, got {self.sigma!r}")
        require(self.init_from is None or (isinstance(self.init_from, str) and self.init_from),
                f"init_from must be a checkpoint path, got {self.init_from!r}")
        require(not self.init_grow or self.init_from is not None,
                "init_grow needs init_from (the checkpoint to grow)")
        check_device_name(self.device)
        require(0 <= self.epsilon <= 1, f"epsilon must be in [0, 1], got {self.epsilon!r}")
        require(self.epsilon_start is None or 0 <= self.epsilon_start <= 1,
                f"epsilon_start must be in [0, 1], got {self.epsilon_start!r}")
        self._check_ramp("epsilon", "decay", "no decay")
        require(self.sigma_start is None or self.sigma_start >= 0,
                f"sigma_start must be >= 0, got {self.sigma_start!r}")
        self._check_ramp("sigma", "noise", "constant")
        require(not self.sigma_ramp or isinstance(get_channel(self.method, 1), DRUChannel),
                f"sigma_ramp moves the DRU's noise, which only methods 'dial' and 'ppo' have; "
                f"method {self.method!r} does not")
        require(self.reward_scale > 0, f"reward_scale must be > 0, got {self.reward_scale!r}")
        require(0 <= self.gamma <= 1, f"gamma must be in [0, 1], got {self.gamma!r}")
        require(self.lr > 0, f"lr must be > 0, got {self.lr!r}")
        require(0 <= self.momentum < 1, f"momentum must be in [0, 1), got {self.momentum!r}")
        require(0 <= self.rms_alpha < 1, f"rms_alpha must be in [0, 1), got {self.rms_alpha!r}")
        require(self.rms_eps > 0, f"rms_eps must be > 0, got {self.rms_eps!r}")
        require(self.adam_eps > 0, f"adam_eps must be > 0, got {self.adam_eps!r}")
        # torch seeds are 64-bit, and evaluation uses seed + EVAL_SEED_OFFSET
        require(isinstance(self.seed, int) and 0 <= self.seed < 2**63,
                f"seed must be an integer in [0, 2**63), got {self.seed!r}")
        require(self.grad_clip >= 0, f"grad_clip must be >= 0, got {self.grad_clip!r}")
        require(self.grad_clip_value >= 0,
                f"grad_clip_value must be >= 0, got {self.grad_clip_value!r}")
        require(self.gumbel_temperature > 0,
                f"gumbel_temperature must be > 0, got {self.gumbel_temperature!r}")
        require(self.entropy_coef >= 0, f"entropy_coef must be >= 0, got {self.entropy_coef!r}")
        require(self.value_coef >= 0, f"value_coef must be >= 0, got {self.value_coef!r}")
        for name in ("ppo_epochs", "ppo_minibatches"):
            value = getattr(self, name)
            require(isinstance(value, int) and not isinstance(value, bool) and value > 0,
                    f"{name} must be a positive integer, got {value!r}")
        require(self.ppo_minibatches <= self.batch_size,
                f"ppo_minibatches ({self.ppo_minibatches}) must be at most batch_size "
                f"({self.batch_size}): a minibatch holds whole episodes")
        require(0 < self.ppo_clip < 1, f"ppo_clip must be in (0, 1), got {self.ppo_clip!r}")
        require(0 <= self.gae_lambda <= 1,
                f"gae_lambda must be in [0, 1], got {self.gae_lambda!r}")
        require(self.critic == "local" or getattr(algorithm_class(self.method), "own_updates",
                                                  False),
                f"critic 'central' is the PPO methods' option; method {self.method!r} has "
                "no critic to centralise")
        require(self.pixel_scale > 0, f"pixel_scale must be > 0, got {self.pixel_scale!r}")
        require(self.loss_scale > 0, f"loss_scale must be > 0, got {self.loss_scale!r}")
        require(0 <= self.graves_decay < 1,
                f"graves_decay must be in [0, 1), got {self.graves_decay!r}")
        require(self.graves_eps > 0, f"graves_eps must be > 0, got {self.graves_eps!r}")
        for name in ("message_relu", "input_bn", "rial_avg_q", "message_logistic",
                     "advantage_norm"):
            value = getattr(self, name)
            require(isinstance(value, bool), f"{name} must be true or false, got {value!r}")
        for name, allowed in CHOICES.items():
            value = getattr(self, name)
            require(value in allowed,
                    f"unknown {name} {value!r}; choose one of {', '.join(allowed)}")
        require(self.td_loss == "squared" or issubclass(algorithm_class(self.method), QLearning),
                f"td_loss {self.td_loss!r} is a loss of TD errors; method {self.method!r} has "
                "none (drop --td-loss)")
        require(self.optimizer == "rmsprop" or self.momentum == 0,
                "momentum is the heavy-ball term of torch's RMSprop: it needs "
                "--optimizer rmsprop")
        require(self.ns_init == "independent" or not self.share_parameters,
                f"ns_init {self.ns_init!r} needs --no-sharing (shared agents have one network)")
        bits = self.message_bits or 1
        width = get_channel(self.method, bits).message_outputs
        if width > bits:  # one output per message, not per bit (RIAL's Q-values): 2**bits
            require(bits <= 8, f"{self.method} needs {width} message outputs (2**message_bits): "
                               f"message_bits <= 8, got {bits}")
        game = self.make_game()  # validates the game options
        require(self.receiver_layout == "slot" or game.n_agents == 2,
                f"receiver_layout 'full' needs a two-agent game (each agent hears the "
                f"other); {self.game} has {game.n_agents}")

    #: the linear schedules: value field -> (its start field, the epochs of its ramp)
    RAMPS = {"epsilon": ("epsilon_start", "epsilon_decay"), "sigma": ("sigma_start", "sigma_ramp")}

    def _check_ramp(self, value: str, what: str, off: str) -> None:
        start_field, length_field = self.RAMPS[value]
        start, length = getattr(self, start_field), getattr(self, length_field)
        require(isinstance(length, int) and not isinstance(length, bool) and length >= 0,
                f"{length_field} must be a non-negative integer, got {length!r}")
        require((length == 0) == (start is None),
                f"{start_field} ({start!r}) and {length_field} ({length!r}) go together: "
                f"where the {what} begins and over how many epochs (0: {off})")
        require(not (self.compile and length),
                f"compile and {length_field} do not combine yet: a compiled epoch holds one "
                f"{value} (drop --compile, or --{length_field.replace('_', '-')} 0)")

    def _at(self, value: str, epoch: int | None) -> float:
        """``value`` in epoch ``epoch`` (0-based; None: after its ramp): linear from its
        start at epoch 0 to the field's own value at the ramp's end, then constant."""
        start_field, length_field = self.RAMPS[value]
        start, length, end = (getattr(self, start_field), getattr(self, length_field),
                              getattr(self, value))
        if start is None or epoch is None or epoch >= length:
            return end
        return start + (end - start) * (epoch / length)

    def epsilon_at(self, epoch: int | None) -> float:
        """The exploration epsilon of epoch ``epoch`` (0-based; None: after the decay)."""
        return self._at("epsilon", epoch)

    def sigma_at(self, epoch: int | None) -> float:
        """The DRU's training noise std in epoch ``epoch`` (0-based; None: after the ramp)."""
        return self._at("sigma", epoch)

    @property
    def validation_episodes(self) -> int:
        """Episodes per validation evaluation (0: none); ``valid_episodes`` resolved."""
        return self.eval_episodes if self.valid_episodes is None else self.valid_episodes

    def game_options(self) -> dict[str, Any]:
        """The options of :func:`make_game` that this config sets."""
        known = {spec.name for spec in game_class(self.game).options}
        require(isinstance(self.game_params, dict),
                f"game_params must be a table of options, got {self.game_params!r}")
        fields = ("n_agents", "n_steps", "message_bits", "mnist_dir", "pixel_scale",
                  "first_actions")
        twice = sorted(set(self.game_params) & set(fields))
        require(not twice, f"game_params: set {twice[0] if twice else ''} with its own "
                           "field (flag), not in game_params")
        options = {
            "n_agents": self.n_agents,
            "n_steps": self.n_steps,
            "message_bits": self.message_bits,
            "mnist_dir": self.mnist_dir,
        }
        given = {k: v for k, v in options.items() if v is not None}
        if "pixel_scale" in known:
            given["pixel_scale"] = self.pixel_scale
        else:
            require(self.pixel_scale == 1.0,
                    f"game {self.game!r} has no pixels: pixel_scale must stay 1")
        if "first_actions" in known:
            given["first_actions"] = self.first_actions
        else:
            require(self.first_actions == "zero",
                    f"game {self.game!r} has no first_actions option: it must stay 'zero'")
        given.update(self.game_params)
        unknown = sorted(set(given) - known)
        if unknown:
            raise ProtocolscopeError(f"game {self.game!r} has no option {unknown[0]!r}")
        return given

    @property
    def algorithm_class(self) -> type:
        """The :class:`~protocolscope.algorithms.Algorithm` class of ``method``."""
        return algorithm_class(self.method)

    def channel(self, message_bits: int) -> Any:
        """The algorithm's :class:`~protocolscope.algorithms.Channel` for ``message_bits``
        digits, with this config's options."""
        return algorithm_class(self.method).channel(message_bits, self)

    def make_game(self) -> Game:
        return make_game(self.game, **self.game_options())

    def make_dru(self, execution: str | None = None) -> DRU:
        """The DIAL channel of this config; ``execution`` overrides ``test_channel``."""
        return DRU(self.sigma, self.threshold, logistic=self.message_logistic,
                   execution=self.test_channel if execution is None else execution)

    def to_dict(self) -> dict[str, Any]:
        """Every field by name, the original code's switches among them (flat)."""
        data = dataclasses.asdict(self)
        original = data.pop("original")
        return {**data, **original}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """A config from its fields; a ``"preset"`` key applies :data:`PRESETS` first."""
        data = dict(data)
        preset = data.pop("preset", None)
        if isinstance(data.get("original"), dict):
            data.update(data.pop("original"))
        fields = {f.name for f in config_fields()}
        unknown = sorted(set(data) - fields)
        require(not unknown, f"unknown config key {unknown[0]!r}" if unknown else "")
        if preset is not None:
            return cls.from_preset(preset, **data)
        return cls(**data)

    @classmethod
    def from_preset(cls, name: str, **fields: Any) -> TrainConfig:
        """The :data:`PRESETS` combination ``name``; the given ``fields`` win over it."""
        require(isinstance(name, str) and name in PRESETS,
                f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
        preset = dict(PRESETS[name])
        game = fields.get("game", cls.game)
        if isinstance(game, str):
            cls_game = game_class(game)
            known = {spec.name for spec in cls_game.options}
            for key in GAME_FIELDS:  # a setting this game does not have is left out
                applies = (getattr(cls_game, "n_agents", None) == 2 if key == "receiver_layout"
                           else key in known)
                if not applies:
                    preset.pop(key, None)
        return cls(**{**preset, **fields})


_dataclass_init = TrainConfig.__init__


def _init(self: TrainConfig, *args: Any, original: OriginalCode | None = None,
          **fields: Any) -> None:
    # the original code's switches may be given flat, as every caller always has
    flat = {name: fields.pop(name) for name in ORIGINAL_FIELDS if name in fields}
    require(original is None or isinstance(original, OriginalCode),
            f"original must be an OriginalCode, got {original!r}")
    _dataclass_init(self, *args, original=dataclasses.replace(original or OriginalCode(),
                                                              **flat), **fields)


_init.__doc__ = _dataclass_init.__doc__
TrainConfig.__init__ = _init  # type: ignore[method-assign]


def config_fields() -> list[dataclasses.Field]:
    """Every setting of a :class:`TrainConfig`, flat: its own fields (but ``original``),
    then :class:`OriginalCode`'s (what ``config.json``, the CLI and sweep specs name)."""
    own = [f for f in dataclasses.fields(TrainConfig) if f.name != "original"]
    return own + list(dataclasses.fields(OriginalCode))


def core_fields() -> list[str]:
    """The names of the core hyperparameters: every setting but the original code's."""
    return [f.name for f in dataclasses.fields(TrainConfig) if f.name != "original"]


def format_value(value: Any) -> str:
    """A config value as a sweep spec and a run name write it: ``true``, ``0.5``, ``2``
    (for 2.0), ``dial``; a table as ``key=value`` pairs joined by ``+``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return str(int(value)) if value.is_integer() else repr(value)
    if value is None:
        return "none"
    if isinstance(value, dict):  # game_params: n_objects=8, or a=1+b=2 for two options
        return "+".join(f"{k}={format_value(v)}" for k, v in value.items())
    return str(value)
