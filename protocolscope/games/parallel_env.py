"""Someone else's environment as a protocolscope game: B copies of a PettingZoo ParallelEnv.

A :class:`ParallelEnvGame` runs ``B`` independent copies of a PettingZoo ``ParallelEnv``
side by side, copy ``i`` reset with its own seed drawn from the episode generator; the
environment's own code moves, rewards and ends every copy.  A small declaration
(:class:`EnvDeclaration`) says which action factor is a message and where it lands:

* a :class:`MessageRoute` per speaker: the speaker's action is ``move + moves * word``
  (the word the slow factor, as PettingZoo's MPE composes them) with ``word`` in
  ``range(vocab)``; the word arrives one step later in the listener's observation, as
  its one-hot at ``obs_slice``;
* the adapter cuts those slices out of the observations and delivers the message
  through protocolscope's channel instead (:meth:`ParallelEnvGame.receive`): DIAL's
  message crosses through the DRU into the listener's network with its gradient, RIAL's
  and NoComm's are discrete bits.  The word written into the environment's step is the
  one the bits name (:meth:`ParallelEnvGame.words`), and every step checks that the
  listener's slice holds exactly that word's one-hot (a wrong declaration is an error).

A word of ``vocab`` values travels as ``message_bits = ceil(log2(vocab))`` bits, word
``k`` as the bits of ``k`` (bit 0 first, as RIAL's message index); the patterns past the
vocabulary name the last word, and a listener that hears a discrete pattern hears the
word's bits (what the environment delivered), so evaluation and the unwrapped
environment agree.  Observations are vectors (``obs_kind = "vector"``): each agent's raw
observation without its heard slices, zero-padded to the longest.  The team reward is
the mean of the agents' rewards, shifted by ``-reference_low / n_steps`` a step (the
rest of ``-reference_low`` at an episode's early end), so that ``oracle_reward()`` can be
``reference_high - reference_low`` (docs/games.md, "mpe-speaker-listener and mpe-reference").
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from protocolscope.errors import ProtocolscopeError, require
from protocolscope.games.base import Game, GameBatch


@dataclass(frozen=True)
class MessageRoute:
    """One speaker's word: its vocabulary and where it lands.

    Attributes
    ----------
    speaker, listener : str
        PettingZoo agent names.
    vocab : int
        Words the speaker may say: its action is ``move + moves * word``.
    obs_slice : (int, int)
        ``[start, stop)`` of the listener's observation that holds the one-hot of the
        word the speaker said on the previous step (zeros before the first).
    """

    speaker: str
    listener: str
    vocab: int
    obs_slice: tuple[int, int]


@dataclass(frozen=True)
class EnvDeclaration:
    """What protocolscope needs to know about a ParallelEnv to train a protocol in it.

    Attributes
    ----------
    make : callable
        ``make(**env_kwargs)`` -> one fresh copy of the ParallelEnv.
    routes : tuple of MessageRoute
        Every message of the environment; a listener hears at most one speaker.
    install_hint : str
        What to install when ``make`` cannot be imported.
    """

    make: Callable[..., Any]
    routes: tuple[MessageRoute, ...]
    install_hint: str = ""


def word_bits(index: Tensor, bits: int) -> Tensor:
    """Message indices (...) -> their bits (..., bits), bit 0 first (RIAL's convention)."""
    return ((index.unsqueeze(-1) >> torch.arange(bits)) & 1).float()


def _index(bits: Tensor) -> Tensor:
    """0/1 bits (..., k) -> their index (...), bit 0 first; the inverse of :func:`word_bits`."""
    return (bits.round().long() << torch.arange(bits.shape[-1])).sum(-1)


class ParallelEnvGame(Game):
    """B copies of a declared PettingZoo ParallelEnv, as a batched protocolscope game.

    A subclass sets ``declaration`` (an :class:`EnvDeclaration`), ``name``,
    ``description``, ``options`` (including ``n_steps``, the horizon), the normalisation
    references and :meth:`env_kwargs`; the MPE games (:mod:`protocolscope.games.mpe`)
    are two such subclasses.
    """

    declaration: ClassVar[EnvDeclaration]
    obs_kind = "vector"
    #: the mean team return of the low and high reference policies (oracle convention)
    reference_low: float = 0.0
    reference_high: float = 1.0
    #: whether :meth:`script`, not the learned agents, says the words
    scripted_speakers: bool = False
    #: how a listener hears a message that is not exact bits (:meth:`receive`): ``"sent"``,
    #: its values as sent; ``"expected"``, the expected bits of the word the environment
    #: would deliver if each bit were 1 with the probability its value gives
    hearing: str = "sent"

    def env_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``declaration.make`` for this game's options."""
        return {}

    # ----------------------------------------------------------------- building
    def _setup(self, n_steps: int) -> None:
        """Read the spaces off one copy, check the declaration against them."""
        require(isinstance(n_steps, int) and not isinstance(n_steps, bool) and n_steps >= 1,
                f"{self.name}: n_steps must be a positive integer, got {n_steps!r}")
        self.n_steps = n_steps
        self._envs: list[Any] = []  # the copies; a batch holds slots into this list
        self._free: list[int] = []
        probe = self._new_env()
        agents = list(probe.possible_agents)
        self.agent_names = tuple(agents)
        self.n_agents = len(agents)
        decl = self.declaration
        for route in decl.routes:
            for who in (route.speaker, route.listener):
                require(who in agents, f"{self.name}: the declaration names agent {who!r}, "
                                       f"not one of {agents}")
        listeners = [r.listener for r in decl.routes]
        require(len(set(listeners)) == len(listeners),
                f"{self.name}: an agent hears two speakers; a record keeps one sender per "
                "receiver (not declarable)")
        speakers = [r.speaker for r in decl.routes]
        require(len(set(speakers)) == len(speakers),
                f"{self.name}: an agent says two words a step (not declarable)")
        vocab = {r.speaker: r.vocab for r in decl.routes}
        self.moves, self.obs_dims = [], []
        for name in agents:
            space = probe.action_space(name)
            n = getattr(space, "n", None)
            require(type(space).__name__ == "Discrete" and isinstance(n, (int, np.integer)),
                    f"{self.name}: {name}'s action space is {space}; only Discrete actions "
                    "can carry a declared word")
            v = vocab.get(name, 1)
            require(int(n) % v == 0, f"{self.name}: {name}'s {n} actions are not moves x "
                                     f"{v} words")
            self.moves.append(int(n) // v)
            shape = probe.observation_space(name).shape
            require(shape is not None and len(shape) == 1,
                    f"{self.name}: {name}'s observations have shape {shape}; only vectors "
                    "are supported")
            self.obs_dims.append(int(shape[0]))
        for route in decl.routes:
            a, b = route.obs_slice
            dim = self.obs_dims[agents.index(route.listener)]
            require(0 <= a < b <= dim and b - a == route.vocab,
                    f"{self.name}: {route.listener}'s slice {route.obs_slice} does not hold a "
                    f"one-hot of {route.vocab} words in its {dim} observations")
        self._free.append(0)
        self._envs.append(probe)
        self.n_actions = max(self.moves)
        self.message_bits = max(1, math.ceil(math.log2(max([r.vocab for r in decl.routes]
                                                             + [2]))))
        n, d_raw = self.n_agents, max(self.obs_dims)
        # each agent's kept raw indices (heard slices cut out), zero-padded to the longest
        keep = []
        for a, name in enumerate(agents):
            cut = set()
            for r in decl.routes:
                if r.listener == name:
                    cut.update(range(*r.obs_slice))
            keep.append([i for i in range(self.obs_dims[a]) if i not in cut])
        d = max(len(k) for k in keep)
        self.obs_shape = (d,)
        self._keep_index = torch.zeros(n, d, dtype=torch.long)
        self._keep_valid = torch.zeros(n, d)
        for a, k in enumerate(keep):
            self._keep_index[a, :len(k)] = torch.tensor(k, dtype=torch.long)
            self._keep_valid[a, :len(k)] = 1.0
        self._d_raw = d_raw
        # routing: hears[r, s] = 1 when agent r hears agent s; each listener's vocabulary
        self._hears = torch.zeros(n, n)
        self._vocab_heard = torch.ones(n, dtype=torch.long)
        self._vocab_said = torch.ones(n, dtype=torch.long)
        for r in decl.routes:
            li, si = agents.index(r.listener), agents.index(r.speaker)
            self._hears[li, si] = 1.0
            self._vocab_heard[li] = r.vocab
            self._vocab_said[si] = r.vocab
        # hearing="expected" (_expected_heard): every bit pattern (W, bits) and the bits of
        # the word each listener is delivered for it (n, W, bits)
        k = self.message_bits
        self._patterns = word_bits(torch.arange(2 ** k), k).bool()
        self._delivered = word_bits(torch.minimum(torch.arange(2 ** k).unsqueeze(0),
                                                  self._vocab_heard.unsqueeze(1) - 1), k)
        #: (n, |U|) bool: agent a's legal actions are its moves, 0 .. moves[a] - 1
        self.legal_moves = torch.arange(self.n_actions).unsqueeze(0) < torch.tensor(
            self.moves).unsqueeze(1)

    def _new_env(self) -> Any:
        try:
            return self.declaration.make(**self.env_kwargs())
        except ImportError as err:
            raise ProtocolscopeError(f"{self.name} needs {err.name or 'a missing package'}: "
                                     f"{self.declaration.install_hint}") from None

    def __getstate__(self) -> dict[str, Any]:
        """A copy of the game (deepcopy, pickle) starts with no environment copies."""
        state = dict(self.__dict__)
        state["_envs"], state["_free"] = [], []
        return state

    # ---------------------------------------------------------------- the copies
    def _lease(self, k: int) -> list[int]:
        while len(self._free) < k:
            self._free.append(len(self._envs))
            self._envs.append(self._new_env())
        slots, self._free = self._free[:k], self._free[k:]
        return slots

    def episode_seeds(self, batch_size: int, generator: torch.Generator,
                      split: str = "train") -> list[int]:
        """The environment seed of each of ``batch_size`` episodes: ``reset`` draws these.

        Training episodes get even seeds and test episodes odd ones, so no test episode
        is ever a training episode.
        """
        draws = torch.randint(0, 2**30, (batch_size,), generator=generator)
        return (2 * draws + (1 if split == "test" else 0)).tolist()

    def _raw(self, obs: Mapping[str, Any], row: np.ndarray) -> None:
        """Write one copy's observation dict into ``row`` (n, d_raw), checking shapes; an
        agent that has left keeps its last observation."""
        for a, name in enumerate(self.agent_names):
            value = obs.get(name)
            if value is None:
                continue
            if value.shape != (self.obs_dims[a],):
                raise ProtocolscopeError(f"{self.name}: {name}'s observation changed shape to "
                                         f"{value.shape} from ({self.obs_dims[a]},)")
            row[a, :self.obs_dims[a]] = value

    def reset(self, batch_size: int, generator: torch.Generator, split: str = "train") -> GameBatch:
        batch = self._new_batch(batch_size, generator, split)
        seeds = self.episode_seeds(batch_size, generator, split)
        slots = self._lease(batch_size)
        raw = np.zeros((batch_size, self.n_agents, self._d_raw), dtype=np.float32)
        for i, (slot, seed) in enumerate(zip(slots, seeds, strict=True)):
            obs, _ = self._envs[slot].reset(seed=seed)
            require(sorted(obs) == sorted(self.agent_names),
                    f"{self.name}: reset gave agents {sorted(obs)}, not {list(self.agent_names)}")
            self._raw(obs, raw[i])
        raw = torch.from_numpy(raw)
        batch.state["slot"] = torch.tensor(slots, dtype=torch.long)
        batch.state["seed"] = torch.tensor(seeds, dtype=torch.long)
        batch.state["raw"] = raw
        batch.state["live"] = torch.ones(batch_size, self.n_agents, dtype=torch.bool)
        batch.state["words"] = torch.full((batch_size, self.n_steps, self.n_agents), -1,
                                          dtype=torch.long)
        batch.state["messages"] = torch.zeros(batch_size, self.n_steps, self.n_agents,
                                              self.message_bits)
        batch.state.update(self.reset_state(raw))
        return batch

    def reset_state(self, raw: Tensor) -> dict[str, Tensor]:
        """Hidden state a subclass reads off the first observations (B, n, d_raw)."""
        return {}

    # ------------------------------------------------------------------- views
    def view(self, raw: Tensor) -> Tensor:
        """(B, n, d_raw) raw observations -> (B, n, d) what the network's TaskNet sees:
        each agent's observation without its heard slices, zero-padded."""
        index = self._keep_index.expand(raw.shape[0], -1, -1)
        return raw.gather(2, index) * self._keep_valid

    def heard_bits(self, raw: Tensor) -> Tensor:
        """(B, n, d_raw) raw observations -> (B, n, bits) the bits of the word each listener
        finds in its slice (zeros where there is none): what the channel delivers to it."""
        b = raw.shape[0]
        out = torch.zeros(b, self.n_agents, self.message_bits)
        for r in self.declaration.routes:  # one per listener, over the whole batch
            li = self.agent_names.index(r.listener)
            onehot = raw[:, li, r.obs_slice[0]:r.obs_slice[1]]
            word = onehot.argmax(-1)
            out[:, li] = word_bits(word, self.message_bits) * onehot.amax(-1, keepdim=True)
        return out

    def words(self, messages: Tensor) -> Tensor:
        """(B, n, bits) 0/1 messages -> (B, n) the word each agent says (0 for non-speakers):
        the index of its bits, patterns past the vocabulary naming the last word."""
        return torch.minimum(_index(messages), self._vocab_said - 1)

    def env_actions(self, actions: Tensor, messages: Tensor | None) -> Tensor:
        """(B, n) protocolscope actions and (B, n, bits) messages -> (B, n) environment
        actions ``move + moves * word``; an illegal move is the no-op 0."""
        moves = torch.tensor(self.moves)
        move = torch.where(actions < moves, actions, torch.zeros_like(actions))
        if messages is None:
            return move
        return move + moves * self.words(messages)

    def script(self, raw: Tensor) -> Tensor:
        """(B, n, d_raw) raw observations -> (B, n, bits) the messages the speakers say
        when ``scripted_speakers`` is set (a subclass's option).

        Such a game plays them in :meth:`step` instead of the learned ones (and
        :func:`~protocolscope.interop.unwrapped.play_unwrapped` in the unwrapped environment), and
        its listeners hear what the environment delivered of them, not the channel.
        """
        raise NotImplementedError

    # --------------------------------------------------------------- interface
    def observe(self, batch: GameBatch, t: int) -> Tensor:
        return self.view(batch.state["raw"])

    def receive(self, batch: GameBatch, t: int, sent: Tensor | None) -> Tensor:
        """Each listener gets its speaker's message: with ``hearing="sent"`` as sent (linear
        in ``sent``), a row of exact 0/1 bits past the vocabulary heard as the last word's
        bits, as the environment delivers it; with ``"expected"``, see
        :meth:`_expected_heard`."""
        if self.scripted_speakers:  # the word the environment delivered
            return self.heard_bits(batch.state["raw"])
        if t == 0 or sent is None:
            return torch.zeros(batch.size, self.n_agents, self.message_bits)
        heard = torch.einsum("rs,bsk->brk", self._hears, sent)
        if self.hearing == "expected":
            return self._expected_heard(heard)
        discrete = ((heard == 0) | (heard == 1)).all(-1)
        last = self._vocab_heard - 1
        past = discrete & (_index(heard.detach()) > last)
        # no early return when nothing is past: a branch on a value would stop a compiled
        # replay (PPO's, --compile) from being one graph
        return torch.where(past.unsqueeze(-1), word_bits(last, self.message_bits), heard)

    def _expected_heard(self, heard: Tensor) -> Tensor:
        """(B, n, bits) values in [0, 1] -> the expected bits of the word each listener is
        delivered when bit k is 1 with probability ``heard[..., k]``, independently: every
        pattern past the listener's vocabulary delivers the last word.  Exact bits give the
        delivered word's bits, as with ``"sent"``; in training a pattern past the vocabulary
        therefore costs what it costs at execution."""
        h = heard.unsqueeze(-2)  # (B, n, 1, bits)
        p = torch.where(self._patterns, h, 1 - h).prod(-1)  # (B, n, W): each pattern's chance
        return torch.einsum("bnw,nwk->bnk", p, self._delivered)

    def said(self, batch: GameBatch, t: int, messages: Tensor) -> Tensor:
        if self.scripted_speakers:  # the script's words, which step wrote into the env
            return batch.state["messages"][:, t].clone()
        return messages

    def heard(self, batch: GameBatch, t: int) -> Tensor:
        heard = self._hears.bool().expand(batch.size, -1, -1)
        return heard & (t > 0)

    def action_mask(self, batch: GameBatch, t: int) -> Tensor:
        mask = self.legal_moves.expand(batch.size, -1, -1) & batch.state["live"].unsqueeze(-1)
        mask = mask.clone()
        mask[..., 0] = True
        return mask

    def step(
        self, batch: GameBatch, t: int, actions: Tensor, messages: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        b = batch.size
        if self.scripted_speakers:
            messages = self.script(batch.state["raw"])
        if messages is not None:
            batch.state["messages"][:, t] = messages.detach().float()
            said = self.words(messages.detach())
            batch.state["words"][:, t] = torch.where(self._vocab_said > 1, said, -1)
        env_actions = self.env_actions(actions, None if messages is None
                                       else messages.detach()).tolist()
        reward = np.zeros(b, dtype=np.float32)
        ended = np.zeros(b, dtype=bool)
        live = batch.state["live"].numpy()  # views: written in place
        raw = batch.state["raw"].numpy()
        slots = batch.state["slot"].tolist()
        running = (~batch.done).nonzero().flatten().tolist()
        names = self.agent_names
        for i in running:  # the environment's cost: one env.step per running copy
            env = self._envs[slots[i]]
            act = {name: env_actions[i][a] for a, name in enumerate(names) if live[i, a]}
            obs, rewards, terms, truncs, _ = env.step(act)
            self._raw(obs, raw[i])
            if rewards:
                reward[i] = sum(rewards.values()) / len(rewards)
            for a, name in enumerate(names):
                if terms.get(name, False) or truncs.get(name, False):
                    live[i, a] = False
            ended[i] = not env.agents
        reward, ended = torch.from_numpy(reward), torch.from_numpy(ended)
        raw = batch.state["raw"]
        if messages is not None and running:
            self._check_words(batch, raw[running], batch.state["words"][running, t])
        ended = (ended | (t == self.n_steps - 1)) & ~batch.done
        # the shift: -reference_low / T on every step, the rest of it on an early last step
        # (a constant per step keeps the TD targets free of a jump at the horizon)
        share = self.reference_low / self.n_steps
        reward = torch.where(~batch.done, reward - share, reward)
        reward = torch.where(ended, reward - share * (self.n_steps - 1 - t), reward)
        batch.done = batch.done | ended
        if bool(batch.done.all()) and bool(ended.any()):  # the copies are free again
            self._free.extend(slots)
        return reward, ended

    def _check_words(self, batch: GameBatch, raw: Tensor, words: Tensor) -> None:
        """The environment delivered exactly the words written into its step."""
        for r in self.declaration.routes:
            li, si = self.agent_names.index(r.listener), self.agent_names.index(r.speaker)
            got = raw[:, li, r.obs_slice[0]:r.obs_slice[1]]
            want = torch.nn.functional.one_hot(words[:, si], r.vocab).float()
            if not torch.equal(got, want):
                raise ProtocolscopeError(
                    f"{self.name}: {r.listener}'s observation[{r.obs_slice[0]}:"
                    f"{r.obs_slice[1]}] is not the one-hot of the word {r.speaker} said: the "
                    "declaration does not describe this environment")

    def oracle_reward(self) -> float:
        return self.reference_high - self.reference_low

    # ------------------------------------------------------- descriptions for analysis
    def record_state(self, batch: GameBatch) -> dict[str, Tensor]:
        keep = ("seed", "words", *self.reset_state_names())
        return {k: batch.state[k] for k in keep}

    def reset_state_names(self) -> tuple[str, ...]:
        """The names :meth:`reset_state` gives (kept in the episode record)."""
        return ()

    def received_from(
        self, state: Mapping[str, np.ndarray], alive: np.ndarray, n_agents: int
    ) -> np.ndarray | None:
        """Each listener hears its declared speaker from step 1 on."""
        e, t = alive.shape
        if n_agents != self.n_agents:
            return None
        routing = np.full((e, t, n_agents), -1, dtype=np.int64)
        for r in self.declaration.routes:
            routing[:, 1:, self.agent_names.index(r.listener)] = self.agent_names.index(
                r.speaker)
        return routing
