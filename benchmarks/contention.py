"""A busy core for the benchmarks: a spinning process started and stopped by the benchmark itself, to
measure how a timing holds up when another job takes one of the machine's cores."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
from collections.abc import Iterator

__all__ = ["busy_core", "SETTINGS"]

SETTINGS: tuple[tuple[str, bool, bool], ...] = (("1 thread", True, False), ("default", False, False),
                                                ("default, busy core", False, True))
"""The settings of a contention run: (label, one thread, a busy core)."""


def _spin() -> None:  # pragma: no cover - runs in the child process
    while True:
        pass


@contextlib.contextmanager
def busy_core(active: bool = True) -> Iterator[None]:
    """Keep one core busy (a spinning child process) inside the block; nothing when not ``active``."""
    if not active:
        yield
        return
    proc = mp.get_context("spawn").Process(target=_spin, daemon=True)
    proc.start()
    try:
        yield
    finally:
        proc.terminate()
        proc.join()
