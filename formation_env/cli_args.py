"""``argparse`` ``type`` converters built on :mod:`formation_env.numbers`, for the project's command lines.

Each factory returns a converter that parses the option's text and checks it with the shared
``check_*`` functions, so a bad number on the command line gets the same wording as a bad config
field. A rejected value raises :class:`argparse.ArgumentTypeError`; argparse then reports it as
``argument --OPTION: must be an integer >= 1, got 0``. Given ``name`` (and ``owner``), the message
names that field as the library would (``PPOConfig.n_envs must be …``), for an option that sets a
config field of another name. List entries are named by their position: ``entry 2 must be …``.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

from .numbers import check_int, check_real

__all__ = ["int_arg", "real_arg", "int_list_arg"]

_UNNAMED = "value"
"""Field label given to the checks when the option names itself (argparse's ``argument --OPTION:``)."""


def _int_or_text(text: str) -> int | str:
    """``text`` as an int, or the text itself (which the check then rejects, quoting it)."""
    try:
        return int(text)
    except ValueError:
        return text


def _float_or_text(text: str) -> float | str:
    try:
        return float(text)
    except ValueError:
        return text


def _checked(check: Callable[..., Any], owner: str | None, name: str | None, *args: Any, **kwargs: Any) -> Any:
    """``check(owner, name, *args, **kwargs)``, its ``ValueError`` as argparse's error (the label dropped
    when ``name`` is None: argparse names the option)."""
    try:
        return check(owner, name or _UNNAMED, *args, **kwargs)
    except ValueError as exc:
        message = str(exc) if name else str(exc).removeprefix(f"{_UNNAMED} ")
        raise argparse.ArgumentTypeError(message) from None


def int_arg(minimum: int, *, owner: str | None = None, name: str | None = None) -> Callable[[str], int]:
    """A converter to an integer >= ``minimum`` (:func:`~formation_env.numbers.check_int`)."""
    def parse(text: str) -> int:
        return _checked(check_int, owner, name, _int_or_text(text.strip()), minimum)
    parse.__name__ = f"int_at_least_{minimum}"
    return parse


def real_arg(*, positive: bool = False, non_negative: bool = False, owner: str | None = None,
             name: str | None = None) -> Callable[[str], float]:
    """A converter to a finite number, > 0 if ``positive``, >= 0 if ``non_negative``
    (:func:`~formation_env.numbers.check_real`)."""
    def parse(text: str) -> float:
        return _checked(check_real, owner, name, _float_or_text(text.strip()), positive=positive,
                        non_negative=non_negative)
    parse.__name__ = "positive_number" if positive else "non_negative_number" if non_negative else "number"
    return parse


def int_list_arg(minimum: int) -> Callable[[str], tuple[int, ...]]:
    """A converter of a comma-separated list (blank entries skipped, at least one given) to a tuple of
    integers >= ``minimum``; a bad entry is named by its position (from 1), in a list of several with
    the whole text quoted."""
    def parse(text: str) -> tuple[int, ...]:
        entries = text.split(",")
        values = []
        for i, entry in enumerate(entries, 1):
            if entry.strip():
                try:
                    values.append(check_int(None, f"entry {i}", _int_or_text(entry.strip()), minimum))
                except ValueError as exc:
                    where = f" (in {text!r})" if len(entries) > 1 else ""
                    raise argparse.ArgumentTypeError(f"{exc}{where}") from None
        if not values:
            raise argparse.ArgumentTypeError(f"must be a comma-separated list of integers >= {minimum}, "
                                             f"got {text!r}")
        return tuple(values)
    parse.__name__ = f"int_list_at_least_{minimum}"
    return parse
