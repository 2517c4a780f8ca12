"""The games: the paper's four and the Lewis game as batched engines, :func:`make_game` to
build one by name, and :func:`register` to add a game from outside the package.

:data:`GAMES` maps each name to its class: the built-in games, those passed to
:func:`register`, those that installed packages declare as entry points of the group
``protocolscope.games`` (``name = "package.module:GameClass"``), and those registered by
the modules or ``.py`` files that the environment variable ``PROTOCOLSCOPE_GAMES`` lists
(separated by ``os.pathsep``; how the command line finds a one-file game); the last two are
loaded on first use.  docs/extending.md walks through adding a game.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import os
import sys
from collections.abc import Iterator, Mapping
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from protocolscope.episodes import Episodes, register_describer
from protocolscope.errors import ProtocolscopeError, require
from protocolscope.games.base import FeatureSpec, Game, GameBatch, OptionSpec, StateSpec
from protocolscope.games.colour_digit import ColourDigit
from protocolscope.games.describe import describe_record
from protocolscope.games.lewis import Lewis
from protocolscope.games.mpe import MPEReference, MPESpeakerListener
from protocolscope.games.multi_step import MultiStep
from protocolscope.games.parity import Parity
from protocolscope.games.switch import Switch

#: the entry point group an installed package names its games in
ENTRY_POINT_GROUP = "protocolscope.games"
#: the environment variable listing modules or .py files that register games
GAMES_VARIABLE = "PROTOCOLSCOPE_GAMES"
#: the MPE tasks need mpe2 (the optional extra ``mpe``) only when one is built
BUILTIN = (Switch, ColourDigit, MultiStep, Parity, Lewis, MPESpeakerListener, MPEReference)


def _identity(cls: type) -> str:
    """A class's name and source file: the same game imported twice (as a module and as a
    file of PROTOCOLSCOPE_GAMES) is one game."""
    try:
        where = str(Path(inspect.getfile(cls)).resolve())
    except (TypeError, OSError):
        where = cls.__module__
    return f"{cls.__qualname__} in {where}"


class GameRegistry(Mapping[str, type[Game]]):
    """Name -> game class; the entry points of :data:`ENTRY_POINT_GROUP` are read on first use."""

    def __init__(self, games: tuple[type[Game], ...]) -> None:
        self._games = {cls.name: cls for cls in games}
        self._entry_points_read = False

    def add(self, cls: type[Game], replace: bool = False) -> None:
        """Register ``cls`` under ``cls.name`` (see :func:`register`)."""
        require(isinstance(cls, type) and issubclass(cls, Game),
                f"register needs a subclass of protocolscope.games.Game, got {cls!r}")
        name = getattr(cls, "name", None)
        require(isinstance(name, str) and name.strip() == name and name != "",
                f"game class {cls.__qualname__} needs a class attribute `name`, a non-empty "
                f"string without surrounding spaces, got {name!r}")
        require(isinstance(getattr(cls, "description", None), str),
                f"game {name!r} needs a class attribute `description` (a string)")
        options = getattr(cls, "options", None)
        require(isinstance(options, tuple) and all(isinstance(o, OptionSpec) for o in options),
                f"game {name!r} needs a class attribute `options`, a tuple of OptionSpec")
        old = self._games.get(name)
        require(old is None or replace or _identity(old) == _identity(cls),
                f"game name {name!r} is taken by {_identity(old) if old else ''}; "
                "pass replace=True to replace it")
        self._games[name] = cls

    def _read_entry_points(self) -> None:
        if self._entry_points_read:
            return
        self._entry_points_read = True  # first: a plug-in that reads GAMES must not recurse
        try:
            self._load_plugins()
        except BaseException:
            self._entry_points_read = False  # the next use reports the broken plug-in again
            raise

    def _load_plugins(self) -> None:
        for point in entry_points(group=ENTRY_POINT_GROUP):
            try:
                cls = point.load()
            except Exception as err:  # a broken plug-in: one line naming it
                raise ProtocolscopeError(f"entry point {point.name!r} = {point.value!r} of "
                                         f"group {ENTRY_POINT_GROUP!r} does not load "
                                         f"({type(err).__name__}: {err})") from None
            require(getattr(cls, "name", None) == point.name,
                    f"entry point {point.name!r} of group {ENTRY_POINT_GROUP!r} names a "
                    f"game whose name is {getattr(cls, 'name', None)!r}")
            if point.name not in self._games:
                self.add(cls)
        for item in filter(None, os.environ.get(GAMES_VARIABLE, "").split(os.pathsep)):
            _import_games(item)

    def __getitem__(self, name: str) -> type[Game]:
        self._read_entry_points()
        return self._games[name]

    def __iter__(self) -> Iterator[str]:
        self._read_entry_points()
        return iter(list(self._games))

    def __len__(self) -> int:
        self._read_entry_points()
        return len(self._games)

    def __contains__(self, name: object) -> bool:
        self._read_entry_points()
        return name in self._games


def _import_games(item: str) -> None:
    """Import a module by name, or a ``.py`` file by path, that registers games."""
    try:
        if item.endswith(".py"):
            path = Path(item)
            require(path.is_file(), f"{GAMES_VARIABLE}: {item}: no such file")
            name = f"protocolscope_games_{path.stem}"
            spec = importlib.util.spec_from_file_location(name, path)
            assert spec is not None and spec.loader is not None
            module = importlib.util.module_from_spec(spec)
            sys.modules[name] = module
            spec.loader.exec_module(module)
        else:
            importlib.import_module(item)
    except ProtocolscopeError:
        raise
    except Exception as err:  # a broken game module: one line naming it
        raise ProtocolscopeError(f"{GAMES_VARIABLE}: {item} does not import "
                                 f"({type(err).__name__}: {err})") from None


GAMES = GameRegistry(BUILTIN)


def register(cls: type[Game], *, replace: bool = False) -> type[Game]:
    """Add a game class so that every part of protocolscope finds it by ``cls.name``.

    ``protocolscope train NAME``, ``evaluate``, ``sample``, ``analyze``, ``games``,
    :func:`make_game`, :class:`~protocolscope.TrainConfig` and the PettingZoo env then work
    for it, and a checkpoint of it loads (in a process that has registered it again).
    Registering the same class (same module and name) again is allowed; another class
    under a taken name needs ``replace=True``.  Usable as a class decorator.

    Parameters
    ----------
    cls : type
        A subclass of :class:`Game` with the class attributes ``name``, ``description``
        and ``options``.
    replace : bool, default False
        Replace the game already registered under that name.

    Returns
    -------
    type
        ``cls``.

    Raises
    ------
    ProtocolscopeError
        For a class that is not a game, lacks one of those attributes, or whose name is
        taken.
    """
    GAMES.add(cls, replace=replace)
    return cls


def game_class(name: str) -> type[Game]:
    """The class registered as ``name``, or a one-line error listing the games."""
    if name not in GAMES:
        raise ProtocolscopeError(
            f"unknown game {name!r}; choose one of {', '.join(GAMES)} (a game from outside "
            f"protocolscope must be registered first: protocolscope.games.register or an "
            f"entry point of group {ENTRY_POINT_GROUP!r}, docs/extending.md)")
    return GAMES[name]


def make_game(name: str, **options: Any) -> Game:
    """Build the game called ``name`` (see ``protocolscope games``) with ``options``."""
    cls = game_class(name)
    known = {spec.name for spec in cls.options}
    unknown = sorted(set(options) - known)
    if unknown:
        allowed = ", ".join(sorted(known)) or "none"
        raise ProtocolscopeError(
            f"game {name!r} has no option {unknown[0]!r} (options: {allowed})"
        )
    return cls(**options)


def registered_game(episodes: Episodes) -> Game | None:
    """The game a record names, built with its options, if that game is registered
    (:func:`register`); else None."""
    if episodes.game not in GAMES:
        return None
    try:
        return make_game(episodes.game, **episodes.game_options)
    except (ProtocolscopeError, TypeError):
        return None


# a record of a registered game that lacks its description gets it from the game
register_describer(lambda episodes: describe_record(registered_game(episodes), episodes))

__all__ = ["ENTRY_POINT_GROUP", "GAMES", "GAMES_VARIABLE", "FeatureSpec", "Game", "GameBatch",
           "GameRegistry", "OptionSpec", "StateSpec", "game_class", "make_game", "register",
           "registered_game"]
