"""One registry type for everything ive knows by name: methods, worlds, tools, oracles, model backends and
agent configs.

A `Registry` is a read-only mapping from names to what they name, in registration order, that also keeps
where each entry came from (built into ive, a plugin, or the script that registered it) and says in one
line what it is: what ``ive list`` prints, as Gymnasium's ``pprint_registry`` does. Each package keeps its
own registry and its own register function (`ive.methods.register_method`, `ive.tools.register_tool`,
...); this module knows none of them.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")

BUILT_IN = "built in"

_SOURCE: ContextVar[str | None] = ContextVar("ive_registry_source", default=None)


@contextmanager
def registering_from(source: str) -> Iterator[None]:
    """Everything registered inside the block comes from `source` (the plugin loader: ``plugin my_stacker
    (IVE_PLUGINS)``), whichever module's code registers it."""
    token = _SOURCE.set(source)
    try:
        yield
    finally:
        _SOURCE.reset(token)


@dataclass(frozen=True)
class Entry(Generic[T]):
    """One registered name: what it names, where it came from, and its one-line description."""

    name: str
    value: T
    origin: str
    doc: str


def first_line(text: str | None) -> str:
    """The first non-empty line of a docstring (or any text), stripped; "" for none."""
    return next((line.strip() for line in (text or "").splitlines() if line.strip()), "")


class Registry(Mapping[str, T], Generic[T]):
    """Names of one kind (`kind`: ``"method"``, ``"tool"``, ...) and what they name, in registration order.

    Read it as a mapping (``name in registry``, ``registry[name]``, iteration over names); add to it with
    `register`, which refuses a name twice. `describe(value)` gives an entry's one line (default: the
    first line of the value's docstring), computed when listed, so a plugin's broken value cannot stop
    its registration.
    """

    def __init__(self, kind: str, describe: Callable[[T], str] | None = None) -> None:
        self.kind = kind
        self._describe = describe or (lambda value: first_line(getattr(value, "__doc__", None)))
        self._values: dict[str, T] = {}
        self._origins: dict[str, str] = {}

    def register(self, name: str, value: T, *, stacklevel: int = 1) -> T:
        """Add `value` as `name`; ValueError if the name is taken. `stacklevel` counts the frames between
        this call and the code whose module the entry's origin names (1: the caller of `register`; 2 from
        a package's own register function), as `warnings.warn` counts them."""
        if name in self._values:
            raise ValueError(f"a {self.kind} named {name!r} is registered already ({self._origins[name]})")
        self._values[name] = value
        self._origins[name] = _origin(stacklevel + 1)
        return value

    def __getitem__(self, name: str) -> T:
        return self._values[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def origin(self, name: str) -> str:
        """Where `name` was registered: `BUILT_IN`, ``plugin MODULE (HOW IT WAS NAMED)`` or ``MODULE``."""
        return self._origins[name]

    def entries(self) -> list[Entry[T]]:
        """Every entry with its origin and description, in registration order."""
        return [Entry(name, value, self._origins[name], self._doc(value)) for name, value in self._values.items()]

    def copy(self) -> Registry[T]:
        """A registry with the same entries (origins kept), which registrations to either do not share."""
        twin: Registry[T] = Registry(self.kind, self._describe)
        twin._values, twin._origins = dict(self._values), dict(self._origins)
        return twin

    def unknown(self, name: object) -> str:
        """The message for a name that is not registered: it, and the names that are."""
        return f"unknown {self.kind} {name!r}; expected one of {', '.join(self._values) or '(none registered)'}"

    def _doc(self, value: T) -> str:
        try:
            return first_line(self._describe(value))
        except Exception as error:  # a plugin's value that cannot say what it is still lists
            return f"(no description: {type(error).__name__}: {error})"


def _origin(stacklevel: int) -> str:
    source = _SOURCE.get()
    if source is not None:
        return source
    try:
        module = sys._getframe(stacklevel).f_globals.get("__name__", "")
    except ValueError:  # no frame that deep
        module = ""
    if module == "ive" or module.startswith("ive."):
        return BUILT_IN
    return module or "unknown"
