"""The codes of the MNIST games: which bits a sender emits for which digit (Fig. 4c).

* :func:`digit_code_table` tabulates ``P(bit = 1 | digit, step)`` for one sender over the
  messages that are received (steps ``0 .. T-2``: the last step's message never is) and
  measures how well the digit can be decoded from the whole code word.
* :func:`colour_digit_protocol` asks what a Colour-Digit sender's message encodes: its
  digit's parity (the optimal protocol), its colour, both or neither.

Both read :class:`~protocolscope.episodes.Episodes` of the games ``multi-step`` and
``colour-digit``; the digit of agent ``a`` is ``episodes.state["digits"][:, a]``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from protocolscope.analysis.readable import Readable
from protocolscope.episodes import Episodes
from protocolscope.errors import require

if TYPE_CHECKING:  # matplotlib is imported lazily: only the plots need it
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

MNIST_GAMES = ("multi-step", "colour-digit")
#: decoding accuracy from which a feature counts as encoded (:func:`colour_digit_protocol`)
PROTOCOL_THRESHOLD = 0.9


def check_agent(episodes: Episodes, agent: int) -> int:
    require(isinstance(agent, (int, np.integer)) and 0 <= agent < episodes.n_agents,
            f"agent must be an integer in 0..{episodes.n_agents - 1}, got {agent!r}")
    return int(agent)


def _state(episodes: Episodes, key: str, agent: int) -> NDArray[np.int64]:
    require(key in episodes.state,
            f"these {episodes.game} episodes lack the hidden state {key!r}")
    values = np.asarray(episodes.state[key])
    require(values.ndim == 2 and values.shape[0] == episodes.n_episodes,
            f"state {key!r} has shape {values.shape}, expected ({episodes.n_episodes}, n)")
    return values[:, agent].astype(np.int64)


def received_messages(episodes: Episodes, agent: int = 0) -> NDArray[np.uint8]:
    """(E, T-1, bits) messages ``agent`` sent on the steps whose message is received.

    In both MNIST games each agent receives the other's previous-step message, so the
    messages of steps ``0 .. T-2`` are received and the last step's is not.
    """
    episodes.require_game(*MNIST_GAMES)
    agent = check_agent(episodes, agent)
    require(episodes.n_steps >= 2, "MNIST episodes need at least 2 steps to send a message")
    require(bool(np.all(episodes.alive[:, : episodes.n_steps - 1])),
            "some MNIST episodes ended early; every step should be alive")
    return np.asarray(episodes.messages[:, : episodes.n_steps - 1, agent, :] > 0, dtype=np.uint8)


def code_words(bits: NDArray) -> NDArray[np.int64]:
    """Integer label of each row's code word: ``(E, ...)`` bits -> (E,) labels ``0..K-1``."""
    flat = np.asarray(bits).reshape(len(bits), -1)
    _, labels = np.unique(flat, axis=0, return_inverse=True)
    return labels.reshape(-1).astype(np.int64)


def map_decoder_accuracy(code: NDArray, target: NDArray) -> float:
    """Accuracy of the best decoder of ``target`` from ``code``, on the same samples.

    The maximum a posteriori decoder predicts, for each distinct code value, the most
    frequent target among the samples with that code; its accuracy is
    ``sum_c max_y count(c, y) / N``.  No decoder of ``code`` does better on these samples.
    """
    code, target = np.asarray(code).reshape(-1), np.asarray(target).reshape(-1)
    require(code.size == target.size and code.size > 0,
            "code and target must be non-empty and of the same length")
    _, ci = np.unique(code, return_inverse=True)
    _, ti = np.unique(target, return_inverse=True)
    table = np.zeros((ci.max() + 1, ti.max() + 1), dtype=np.int64)
    np.add.at(table, (ci.reshape(-1), ti.reshape(-1)), 1)
    return float(table.max(axis=1).sum() / code.size)


def code_ceiling(n_bits: int, class_probs: NDArray | None = None, n_classes: int = 10) -> float:
    """Best accuracy of naming a class from an ``n_bits``-bit code word.

    A code word has ``2**n_bits`` values and a decoder maps each to one class, so at
    most ``2**n_bits`` classes are ever named correctly; the best code spends its words
    on the most probable classes and scores their total probability.  ``class_probs``
    defaults to ``n_classes`` equally likely classes (the MNIST splits here are
    class-balanced): 1 bit names 2 of 10 digits, 0.2; 4 bits name all 10, 1.0.

    On Multi-Step MNIST with ``T`` steps of ``b`` bits the guesser receives
    ``(T - 1) * b`` bits, and the normalised reward of any protocol that sends binary
    messages is at most this ceiling.  A training reward above it (through the noisy,
    continuous channel) shows that the agents carry more than the binary channel holds:
    they over-encode (Appendix C).
    """
    require(isinstance(n_bits, (int, np.integer)) and n_bits >= 0,
            f"n_bits must be a non-negative integer, got {n_bits!r}")
    if class_probs is None:
        require(isinstance(n_classes, (int, np.integer)) and n_classes >= 1,
                f"n_classes must be a positive integer, got {n_classes!r}")
        probs = np.full(int(n_classes), 1.0 / int(n_classes))
    else:
        probs = np.asarray(class_probs, dtype=np.float64).reshape(-1)
        require(probs.size > 0 and bool(np.all(probs >= 0)) and abs(probs.sum() - 1) < 1e-6,
                "class_probs must be non-negative and sum to 1")
    words = 2 ** int(min(n_bits, 62))
    return float(np.sort(probs)[::-1][:words].sum())


def _held_out_accuracy(code: NDArray, target: NDArray, seed: int) -> float:
    """Fit the MAP decoder on a random half, score it on the other half."""
    n = code.size
    if n < 2:
        return float("nan")
    order = np.random.default_rng(seed).permutation(n)
    train, test = order[: n // 2], order[n // 2 :]
    fallback = np.bincount(target[train]).argmax()  # code words unseen in training
    decode: dict[int, int] = {}
    for c in np.unique(code[train]):
        decode[int(c)] = int(np.bincount(target[train][code[train] == c]).argmax())
    predicted = np.array([decode.get(int(c), fallback) for c in code[test]])
    return float(np.mean(predicted == target[test]))


@dataclass(frozen=True)
class DigitCode(Readable):
    """A sender's code of its digit (the result of :func:`digit_code_table`).

    Attributes
    ----------
    table : numpy.ndarray
        (10, S * bits) ``P(bit = 1 | digit)`` for each received step and bit; column
        ``s * bits + b`` is bit ``b`` of step ``s`` (0-based).  NaN for digits never seen.
    counts : numpy.ndarray
        (10,) episodes per digit.
    codebook : tuple of str
        Each digit's most frequent code word as a string of 0/1 (``""`` if never seen).
    n_code_words : int
        Distinct code words used.
    decoding_accuracy : float
        Accuracy of the MAP decoder of the digit from the full code word, fitted and scored
        on the same episodes.
    held_out_accuracy : float
        The same decoder fitted on a random half of the episodes and scored on the other
        half (unseen code words get the most frequent digit).
    chance : float
        Accuracy of always guessing the most frequent digit.
    n_steps, message_bits : int
        Received steps (``T - 1``) and bits per step.
    agent : int
        The sender.
    """

    table: NDArray[np.float64]
    counts: NDArray[np.int64]
    codebook: tuple[str, ...]
    n_code_words: int
    decoding_accuracy: float
    held_out_accuracy: float
    chance: float
    n_steps: int
    message_bits: int
    agent: int

    def column_labels(self) -> list[str]:
        """``"t1"``, ``"t2"``, ... (1-based steps), with ``".b0"`` etc. for several bits."""
        if self.message_bits == 1:
            return [f"t{s + 1}" for s in range(self.n_steps)]
        return [f"t{s + 1}.b{b}" for s in range(self.n_steps) for b in range(self.message_bits)]

    def plot(self, ax: Axes | None = None) -> Figure:
        """Heatmap of ``table``: digits down, steps (and bits) across, as in Fig. 4c.

        Parameters
        ----------
        ax : matplotlib.axes.Axes, optional
            Where to draw; by default on a new pyplot-free ``Figure``.

        Returns
        -------
        matplotlib.figure.Figure
            The figure holding ``ax``.
        """
        if ax is None:
            from matplotlib.figure import Figure

            fig = Figure(figsize=(1.2 + 0.6 * self.table.shape[1], 4.2), layout="constrained")
            ax = fig.add_subplot()
        image = ax.imshow(self.table, vmin=0.0, vmax=1.0, cmap="Greys", aspect="auto")
        for (d, c), p in np.ndenumerate(self.table):
            if np.isfinite(p):
                ax.text(c, d, f"{p:.2f}", ha="center", va="center", fontsize=7,
                        color="white" if p > 0.5 else "black")
        ax.set_xticks(range(self.table.shape[1]), self.column_labels())
        ax.set_yticks(range(10))
        ax.set_xlabel("step (message received)")
        ax.set_ylabel("digit")
        ax.set_title(f"agent {self.agent + 1}: decoding {self.decoding_accuracy:.2f} "
                     f"(chance {self.chance:.2f})", fontsize=9)
        ax.figure.colorbar(image, ax=ax, label="P(bit = 1)")
        return ax.figure


def digit_code_table(episodes: Episodes, agent: int = 0, seed: int = 0) -> DigitCode:
    """``P(bit = 1 | digit, step)`` of one sender and how well its code names its digit.

    Parameters
    ----------
    episodes : Episodes
        Episodes of ``multi-step`` or ``colour-digit``.
    agent : int, default 0
        The sender (0 or 1).
    seed : int, default 0
        Seed of the half/half split behind ``held_out_accuracy``.

    Returns
    -------
    DigitCode
        The table, per-digit counts, codebook and decoding accuracies.

    Raises
    ------
    ProtocolscopeError
        For episodes of another game or an unknown agent.
    """
    bits = received_messages(episodes, agent)  # (E, S, B)
    digits = _state(episodes, "digits", agent)
    require(bool(np.all((digits >= 0) & (digits <= 9))), "digits must lie in 0..9")
    e, s, b = bits.shape
    flat = bits.reshape(e, s * b).astype(np.float64)
    counts = np.bincount(digits, minlength=10)
    sums = np.zeros((10, s * b))
    np.add.at(sums, digits, flat)
    with np.errstate(invalid="ignore", divide="ignore"):
        table = np.where(counts[:, None] > 0, sums / counts[:, None], np.nan)
    words = ["".join(str(int(v)) for v in row) for row in bits.reshape(e, s * b)]
    tallies: list[Counter[str]] = [Counter() for _ in range(10)]
    for word, digit in zip(words, digits, strict=True):
        tallies[digit][word] += 1
    # the most frequent word of each digit; ties go to the smaller word, so it is reproducible
    codebook = [min(t.items(), key=lambda kv: (-kv[1], kv[0]))[0] if t else "" for t in tallies]
    code = code_words(bits)
    return DigitCode(
        table=table,
        counts=counts.astype(np.int64),
        codebook=tuple(codebook),
        n_code_words=int(code.max() + 1),
        decoding_accuracy=map_decoder_accuracy(code, digits),
        held_out_accuracy=_held_out_accuracy(code, digits, seed),
        chance=float(counts.max() / e),
        n_steps=s,
        message_bits=b,
        agent=agent,
    )


@dataclass(frozen=True)
class ColourDigitProtocol(Readable):
    """What a Colour-Digit sender's message encodes (the result of
    :func:`colour_digit_protocol`).

    Attributes
    ----------
    table : numpy.ndarray
        (2, 2, bits) ``P(bit = 1 | colour, parity)``; colour 0/1, parity 0 (even) / 1 (odd).
        NaN where a (colour, parity) pair never occurs.
    counts : numpy.ndarray
        (2, 2) episodes per (colour, parity).
    parity_accuracy, colour_accuracy : float
        Accuracy of the MAP decoder of the parity (of the colour) from the message.
    parity_chance, colour_chance : float
        Accuracy of always guessing the more frequent parity (colour).
    activation : numpy.ndarray
        (2, 2, bits) median of the sender's message before the channel
        (``episodes.messages_raw``: DIAL's ``m``, whose threshold is 0) per (colour,
        parity).  A cell near 0 sends an intermediate level through the noisy training
        channel, and its discretised bit is at the mercy of small drifts of ``m``.
    verdict : str
        ``"parity"``, ``"colour"``, ``"both"`` or ``"none"``: which of the two is decodable
        with accuracy at least ``threshold``.
    threshold : float
        The accuracy threshold of the verdict.
    step, agent : int
        The message step (0-based) and the sender.
    """

    table: NDArray[np.float64]
    counts: NDArray[np.int64]
    activation: NDArray[np.float64]
    parity_accuracy: float
    colour_accuracy: float
    parity_chance: float
    colour_chance: float
    verdict: str
    threshold: float
    step: int
    agent: int

    def plot(self, ax: Axes | None = None) -> Figure:
        """Heatmap of ``P(bit = 1 | colour, parity)``: one 2 x 2 block per bit, side by side.

        Parameters
        ----------
        ax : matplotlib.axes.Axes, optional
            Where to draw; by default on a new pyplot-free ``Figure``.

        Returns
        -------
        matplotlib.figure.Figure
            The figure holding ``ax``.
        """
        bits = self.table.shape[2]
        if ax is None:
            from matplotlib.figure import Figure

            fig = Figure(figsize=(1.5 + 2.0 * bits, 3.0), layout="constrained")
            ax = fig.add_subplot()
        grid = np.concatenate([self.table[:, :, k] for k in range(bits)], axis=1)  # (2, 2 bits)
        image = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="Greys", aspect="auto")
        for (r, c), p in np.ndenumerate(grid):
            if np.isfinite(p):
                ax.text(c, r, f"{p:.2f}", ha="center", va="center", fontsize=8,
                        color="white" if p > 0.5 else "black")
        labels = ["even", "odd"] if bits == 1 else [
            f"b{k} {q}" for k in range(bits) for q in ("even", "odd")]
        ax.set_xticks(range(2 * bits), labels)
        ax.set_yticks([0, 1], ["colour 0", "colour 1"])
        ax.set_xlabel("digit parity")
        ax.set_title(f"{self.verdict}: parity {self.parity_accuracy:.2f}, "
                     f"colour {self.colour_accuracy:.2f}", fontsize=9)
        ax.figure.colorbar(image, ax=ax, label="P(bit = 1)")
        return ax.figure


def colour_digit_protocol(
    episodes: Episodes,
    agent: int = 0,
    step: int = 0,
    threshold: float = PROTOCOL_THRESHOLD,
) -> ColourDigitProtocol:
    """Does a Colour-Digit sender's message encode its digit's parity, its colour, or both?

    The parity (or colour) counts as encoded when the MAP decoder of it from the message of
    ``step`` (all its bits as one code word) is right at least ``threshold`` of the time.
    With one bit at most one of the two can be encoded unless they are correlated; a
    message that encodes neither is decoded at about the chance level, 0.5.

    Parameters
    ----------
    episodes : Episodes
        Episodes of ``colour-digit``.
    agent : int, default 0
        The sender.
    step : int, default 0
        The message step (0-based), one of the received steps ``0 .. T-2``.
    threshold : float, default 0.9
        Accuracy from which a feature counts as encoded.

    Returns
    -------
    ColourDigitProtocol
        The table, both decoding accuracies and the verdict.
    """
    episodes.require_game("colour-digit")
    bits = received_messages(episodes, agent)
    require(isinstance(step, (int, np.integer)) and 0 <= step < bits.shape[1],
            f"step must be an integer in 0..{bits.shape[1] - 1}, got {step!r}")
    require(0.5 < threshold <= 1.0, f"threshold must be in (0.5, 1], got {threshold!r}")
    message = bits[:, step, :]  # (E, bits)
    parity = _state(episodes, "digits", agent) % 2
    colour = _state(episodes, "colours", agent)
    require(bool(np.all((colour == 0) | (colour == 1))), "colours must be 0 or 1")
    counts = np.zeros((2, 2), dtype=np.int64)
    np.add.at(counts, (colour, parity), 1)
    sums = np.zeros((2, 2, message.shape[1]))
    np.add.at(sums, (colour, parity), message.astype(np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        table = np.where(counts[..., None] > 0, sums / counts[..., None], np.nan)
    raw = np.asarray(episodes.messages_raw[:, step, agent, :], dtype=np.float64)
    activation = np.full((2, 2, message.shape[1]), np.nan)
    for c in (0, 1):
        for p in (0, 1):
            if counts[c, p]:
                activation[c, p] = np.median(raw[(colour == c) & (parity == p)], axis=0)
    code = code_words(message)
    parity_acc = map_decoder_accuracy(code, parity)
    colour_acc = map_decoder_accuracy(code, colour)
    has_parity, has_colour = parity_acc >= threshold, colour_acc >= threshold
    verdict = ("both" if has_parity and has_colour else "parity" if has_parity
               else "colour" if has_colour else "none")
    return ColourDigitProtocol(
        table=table,
        counts=counts,
        activation=activation,
        parity_accuracy=parity_acc,
        colour_accuracy=colour_acc,
        parity_chance=float(np.bincount(parity, minlength=2).max() / parity.size),
        colour_chance=float(np.bincount(colour, minlength=2).max() / colour.size),
        verdict=verdict,
        threshold=float(threshold),
        step=int(step),
        agent=int(agent),
    )


def reveal_value(episodes: Episodes, sent0: str, sent1: str) -> float | None:
    """The best normalised reward when agent 0's message reveals ``sent0`` and agent 1's
    ``sent1`` (verdicts of :func:`colour_digit_protocol`), as the game described it into
    the record (``meta["facts"]["reveal_values"]``, from
    :func:`protocolscope.games.colour_digit.colour_digit_value`); None for a record without
    that table (one written before it was recorded, another game)."""
    table = episodes.meta.get("facts", {}).get("reveal_values")
    return None if table is None else float(table[f"{sent0},{sent1}"])


def mnist_protocol_view(episodes: Episodes) -> tuple[list[str], dict, dict]:
    """The MNIST games' view in ``protocolscope analyze``: each agent's digit code table
    and, in Colour-Digit, the parity/colour verdicts; as (text lines, metrics, figures)."""
    lines: list[str] = []
    metrics: dict = {}
    figures: dict = {}
    for agent in range(episodes.n_agents):
        code = digit_code_table(episodes, agent=agent)
        lines += [f"Agent {agent + 1}: P(bit = 1 | digit, step) "
                  f"(decoding accuracy {code.decoding_accuracy:.3f}, held-out "
                  f"{code.held_out_accuracy:.3f}, chance {code.chance:.3f})",
                  "digit  " + "  ".join(code.column_labels())]
        for digit, row in enumerate(code.table):
            lines.append(f"{digit:>5}  " + "  ".join(f"{p:4.2f}" for p in row))
        lines.append("")
        metrics[f"digit_code_agent{agent + 1}"] = {
            "decoding_accuracy": code.decoding_accuracy,
            "held_out_accuracy": code.held_out_accuracy, "chance": code.chance,
            "table": code.table.tolist()}
        figures[f"code_agent{agent + 1}.png"] = code.plot()
    if episodes.game == "colour-digit":
        protos = [colour_digit_protocol(episodes, agent=a) for a in (0, 1)]
        for proto in protos:
            lines.append(f"Colour-digit protocol of agent {proto.agent + 1}: {proto.verdict} "
                         f"(parity decoded {proto.parity_accuracy:.3f}, colour "
                         f"{proto.colour_accuracy:.3f})")
            metrics[f"colour_digit_protocol_agent{proto.agent + 1}"] = {
                "verdict": proto.verdict, "parity_accuracy": proto.parity_accuracy,
                "colour_accuracy": proto.colour_accuracy}
            figures[f"colour_digit_protocol_agent{proto.agent + 1}.png"] = proto.plot()
        value = reveal_value(episodes, protos[0].verdict, protos[1].verdict)
        if value is not None:
            lines.append(f"These two protocols are worth at most {value:.2f} of the oracle's "
                         "reward (1.00: both send their parity)")
            metrics["colour_digit_value"] = value
    return lines, metrics, figures


#: the paper-specific protocol views of this module, by game (``protocolscope analyze``)
PROTOCOL_VIEWS = {name: mnist_protocol_view for name in MNIST_GAMES}


#: the value of a pair of verdicts is a fact of the game's rules (it describes it into the
#: record, :func:`reveal_value`)
