"""Former names that still work: one warning format, a keyword-renaming decorator, a CLI value converter.

Every former name warns with :class:`RenamedWarning`, a :class:`DeprecationWarning` (``"OLD is
deprecated; use NEW"``), pointed at the code that used it. Python shows a ``DeprecationWarning`` only
when it is pointed at ``__main__``; the command-line tools call :func:`show_renamed_warnings` so that
their users see these ones.
"""

from __future__ import annotations

import functools
import logging
import sys
import warnings
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any, TypeVar

__all__ = ["RenamedWarning", "warn_renamed", "show_renamed_warnings", "renamed_keywords", "renamed_choice",
           "RenamedAttribute"]

_T = TypeVar("_T")

RENAMED_MESSAGE = r".+ is deprecated; use .+"
"""Regular expression of the message of every :func:`warn_renamed` warning."""


class RenamedWarning(DeprecationWarning):
    """A former name of the project was used (``"OLD is deprecated; use NEW"``); only
    :func:`warn_renamed` issues it, so a filter on it leaves other libraries' warnings alone."""


def warn_renamed(old: str, new: str, *, stacklevel: int = 2) -> None:
    """Warn (:class:`RenamedWarning`, a ``DeprecationWarning``) that ``old`` is now called ``new``.

    ``stacklevel`` counts from the caller of this function, as :func:`warnings.warn` counts from its
    own caller: 1 names the caller, 2 (default) the caller's caller.
    """
    warnings.warn(f"{old} is deprecated; use {new}", RenamedWarning, stacklevel=stacklevel + 1)


def show_renamed_warnings() -> None:
    """Show the project's former-name warnings (once per place of use, on stderr) whatever module they
    are pointed at; other ``DeprecationWarning`` s keep Python's default (hidden outside ``__main__``).

    For a program's entry point. Does nothing when the interpreter was given warning options
    (``-W`` or ``PYTHONWARNINGS``): those decide. Calling it again adds no second filter.
    """
    if not sys.warnoptions:
        warnings.filterwarnings("default", message=RENAMED_MESSAGE, category=RenamedWarning)


class RenamedAttribute:
    """Class attribute: the former, read-only name of the attribute ``new`` (reading it warns).

    ``offset = RenamedAttribute("lookahead")`` in a class body makes ``obj.offset`` return
    ``obj.lookahead`` with a :class:`DeprecationWarning` naming both.
    """

    def __init__(self, new: str) -> None:
        self.new = new
        self.__doc__ = f"Former name of :attr:`{new}` (``DeprecationWarning``)."

    def __set_name__(self, owner: type, name: str) -> None:
        self.old, self.owner = name, owner.__name__

    def __get__(self, obj: Any, objtype: type | None = None) -> Any:
        if obj is None:
            return self
        warn_renamed(f"{self.owner}.{self.old}", f"{self.owner}.{self.new}")
        return getattr(obj, self.new)


def renamed_keywords(**renames: str | tuple[str, Callable[[Any], Any]]) -> Callable[[_T], _T]:
    """Decorator: a function (or a class, whose ``__init__`` is wrapped) that still takes former keywords.

    ``old="new"``: a call with ``old=x`` warns and passes ``new=x``; ``old=("new", convert)`` passes
    ``new=convert(x)``. One warning per call names every former keyword it used; giving a former and
    a new name together raises ``TypeError`` naming both. Calls without a former keyword pay one
    ``if`` on the keyword dict.
    """
    table = {old: (new, None) if isinstance(new, str) else (new[0], new[1]) for old, new in renames.items()}

    def decorate(obj: Any) -> Any:
        if isinstance(obj, type):
            obj.__init__ = decorate(obj.__init__)
            return obj
        owner = obj.__qualname__.removesuffix(".__init__")

        @functools.wraps(obj)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            if kwargs and not table.keys().isdisjoint(kwargs):
                used = [k for k in kwargs if k in table]
                for old in used:
                    new, convert = table[old]
                    if new in kwargs:
                        raise TypeError(f"{owner}() got both {old}= (its former name) and {new}=; give {new}= only")
                    value = kwargs.pop(old)
                    kwargs[new] = value if convert is None else convert(value)
                warn_renamed(f"{owner}({', '.join(f'{k}=...' for k in used)})",
                             ", ".join(f"{table[k][0]}=..." for k in used), stacklevel=2)
            return obj(*args, **kwargs)
        return wrapper
    return decorate


def renamed_choice(option: str, renames: Mapping[str, str], log: logging.Logger) -> Callable[[str], str]:
    """An ``argparse`` ``type`` for a command-line option whose values were renamed: a former value is
    replaced by its new name and a warning is logged on ``log`` (the CLI's way of reporting)."""
    table = MappingProxyType(dict(renames))

    def convert(text: str) -> str:
        new = table.get(text)
        if new is None:
            return text
        log.warning("%s %s is deprecated; use %s %s", option, text, option, new)
        return new
    convert.__name__ = option.lstrip("-").replace("-", "_")
    return convert
