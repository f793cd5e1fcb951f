"""Map a function over jobs in this process or on Ray workers, each worker single-threaded.

:func:`worker_pool` yields a ``map(fn, jobs) -> results`` (results in the jobs' order). With one
worker and no address it runs the jobs here, one after the other; otherwise on Ray: a local
instance with ``workers`` CPUs, or the cluster at ``address`` (``ray start --head`` on the head
node). A running Ray (``ray.is_initialized()``) is used as it is and left running. Each job asks for
one CPU and runs with BLAS, OpenMP and torch at one thread (:data:`THREAD_ENV`), so K workers use K
cores. ``fn`` must be a module-level function (Ray imports it by name) and jobs and results picklable.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

__all__ = ["THREAD_ENV", "single_threaded", "worker_pool", "ray_running", "available_workers"]

logger = logging.getLogger(__name__)

THREAD_ENV: dict[str, str] = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
"""Environment of every worker: BLAS and OpenMP at one thread, so K workers use K cores."""

_J = TypeVar("_J")
_R = TypeVar("_R")
Mapper = Callable[[Callable[[_J], _R], Sequence[_J]], list[_R]]


def single_threaded() -> None:
    """Put this process's thread pools at one thread (torch, and BLAS / OpenMP for what starts later)."""
    for key, value in THREAD_ENV.items():
        os.environ.setdefault(key, value)
    import torch

    torch.set_num_threads(1)


def available_workers() -> int:
    """The cores this process may use (its CPU affinity)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _call_single_threaded(fn: Callable[[Any], Any], job: Any) -> Any:
    single_threaded()
    return fn(job)


@contextlib.contextmanager
def worker_pool(workers: int = 1, address: str | None = None) -> Iterator[Mapper]:
    """A ``map(fn, jobs)`` over ``workers`` single-threaded workers (see the module docstring).

    Raises ``RuntimeError`` naming the address when the Ray cluster cannot be reached.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"worker_pool: workers must be an integer >= 1, got {workers!r}")
    if workers == 1 and not address:
        def local(fn: Callable[[_J], _R], jobs: Sequence[_J]) -> list[_R]:
            import torch

            before = torch.get_num_threads()
            try:
                return [_call_single_threaded(fn, j) for j in jobs]
            finally:
                torch.set_num_threads(before)
        yield local
        return
    import ray

    with ray_running(workers, address):
        remote = ray.remote(num_cpus=1, max_retries=2)(_call_single_threaded)

        def on_ray(fn: Callable[[_J], _R], jobs: Sequence[_J]) -> list[_R]:
            fn_ref = ray.put(fn)
            return ray.get([remote.remote(fn_ref, j) for j in jobs])

        yield on_ray


@contextlib.contextmanager
def ray_running(cpus: int | None = None, address: str | None = None,
                resources: dict[str, float] | None = None) -> Iterator[bool]:
    """Ray for the block: a running Ray (``ray.is_initialized()``) is used as it is and left running;
    otherwise the cluster at ``address``, or a local instance with ``cpus`` CPUs (default: the cores
    this process may use) and custom ``resources``, is started with single-threaded workers
    (:data:`THREAD_ENV`) and shut down at the end. Yields whether it started Ray.

    Raises ``RuntimeError`` naming the address when the cluster cannot be reached.
    """
    import ray

    started = False
    if not ray.is_initialized():
        opts: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING,
                                    runtime_env={"env_vars": dict(THREAD_ENV)})
        try:
            if address:
                ray.init(address=address, **opts)
            else:
                ray.init(num_cpus=cpus or available_workers(), resources=resources, **opts)
        except ConnectionError as exc:
            raise RuntimeError(f"cannot reach the Ray cluster at {address!r}: {exc}") from exc
        started = True
    try:
        yield started
    finally:
        if started:
            ray.shutdown()
