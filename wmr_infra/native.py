"""Native code: C source built into a cached shared library, its functions loaded through ctypes, and
the thread defaults of the compiled batch loops.

Used by the simulator's native step, the compiled NMPC solves and DLPC's compiled sweep. A library is
cached on disk under ``$XDG_CACHE_HOME/wmr-formation`` (else a private per-user temp folder), keyed by
the hash of its source and flags, so each distinct source is compiled once per machine. The compiler
is ``$CC``, else ``cc``, ``gcc`` or ``clang`` on the path.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["COMPILE_FLAGS", "EXACT_FLAGS", "NUMPY_SUM_C", "compile_library", "load_c_function", "load_exact",
           "function_address",
           "available_cores", "default_threads", "resolve_threads", "passive_openmp_waits"]

logger = logging.getLogger(__name__)

COMPILE_FLAGS: tuple[tuple[str, ...], ...] = (("-O2", "-fopenmp"), ("-O2", "-Wno-unknown-pragmas"))
"""Tried in order: with OpenMP (multi-threaded batches), then without."""
EXACT_FLAGS: tuple[tuple[str, ...], ...] = (("-O2", "-ffp-contract=off"),)
"""For C code that follows numpy code operation by operation: no fused multiply-adds, so both give
the same bits."""


def available_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def passive_openmp_waits() -> None:
    """Let OpenMP threads sleep at a barrier instead of spinning (``OMP_WAIT_POLICY=PASSIVE``) unless
    the user set ``OMP_WAIT_POLICY`` or ``GOMP_SPINCOUNT``. Beside another job, a spinning team whose
    partner has lost its core burns the remaining one waiting, and a threaded step becomes several
    times slower than one thread; sleeping costs a little on an idle machine. OpenMP reads the setting
    once, when its runtime loads (torch's, at ``import torch``), so only a program's entry point can
    make it: the command-line tools call this first; a script that asks for threads sets the variable
    itself (``formation-bench scale --contention`` measures the difference)."""
    if "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"


def default_threads() -> int:
    """Threads of the compiled batch loops when none are asked for: ``OMP_NUM_THREADS`` if it is set
    (its first value), else 1, and never more than :func:`available_cores`. One thread by default
    because several experiments (or sweep workers) usually share the machine, and a spinning OpenMP
    team on a taken core is many times slower than one thread."""
    text = os.environ.get("OMP_NUM_THREADS", "").split(",")[0].strip()
    asked = int(text) if text.isdigit() and int(text) > 0 else 1
    return min(asked, available_cores())


def resolve_threads(threads: int | None) -> int:
    """``threads`` capped at :func:`available_cores` (the process's CPU affinity); None: :func:`default_threads`."""
    return default_threads() if threads is None else max(1, min(int(threads), available_cores()))


def _cache_dir() -> Path:
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(root) / "wmr-formation"


def _private_temp_dir() -> Path:
    """A per-user build directory in the temp folder, refused unless owned by us with mode 0700."""
    uid = os.getuid() if hasattr(os, "getuid") else 0
    path = Path(tempfile.gettempdir()) / f"wmr-formation-{uid}"
    path.mkdir(mode=0o700, exist_ok=True)
    info = path.lstat()
    if hasattr(os, "getuid") and (info.st_uid != uid or info.st_mode & 0o077 or path.is_symlink()):
        raise OSError(f"{path} is not a private directory of this user")
    return path


NUMPY_SUM_C = r"""
/* A sum of n doubles, stride apart, in the order numpy's pairwise summation adds them (so that C and
   numpy reductions give the same bits): sequential below 8 terms, eight partial sums up to 128, halves
   beyond; numpy adds the result to its identity, +0 (so that -0 terms sum to +0). */
static double np_pairwise(const double* a, long long n, long long stride) {
  if (n < 8) {
    double s = 0.0;
    for (long long i = 0; i < n; ++i) s += a[i * stride];
    return s;
  }
  if (n <= 128) {
    double r[8];
    long long i;
    for (int j = 0; j < 8; ++j) r[j] = a[j * stride];
    for (i = 8; i < n - (n % 8); i += 8)
      for (int j = 0; j < 8; ++j) r[j] += a[(i + j) * stride];
    double s = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
    for (; i < n; ++i) s += a[i * stride];
    return s;
  }
  long long h = n / 2;
  h -= h % 8;
  return np_pairwise(a, h, stride) + np_pairwise(a + h * stride, n - h, stride);
}

static double np_sum(const double* a, long long n, long long stride) { return 0.0 + np_pairwise(a, n, stride); }
"""
"""C source of ``np_sum``, for generated code that reduces what numpy code beside it reduces."""


def compile_library(source: str, prefix: str, flag_sets: Sequence[Sequence[str]] = COMPILE_FLAGS) -> Path:
    """Path of the shared library built from C ``source`` (cached; named ``{prefix}_{hash}.so``).

    The flag sets are tried in order until one compiles. Raises ``RuntimeError`` when there is no
    compiler, no set of flags works, or no cache directory is writable.
    """
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if not compiler:
        raise RuntimeError("no C compiler found (set CC)")
    errors = []
    for flags in flag_sets:
        digest = hashlib.sha256(("\0".join(flags) + source).encode()).hexdigest()[:24]
        for make_dir in (_cache_dir, _private_temp_dir):
            try:
                directory = make_dir()
                lib = directory / f"{prefix}_{digest}.so"
                if lib.exists():
                    return lib
                directory.mkdir(parents=True, exist_ok=True)
                with tempfile.TemporaryDirectory(dir=directory) as work:
                    c_file = Path(work) / f"{prefix}.c"
                    c_file.write_text(source)
                    out = Path(work) / f"{prefix}.so"
                    subprocess.run([compiler, *flags, "-shared", "-fPIC", "-o", str(out), str(c_file)],
                                   check=True, capture_output=True, text=True)
                    os.replace(out, lib)
                return lib
            except OSError:
                continue  # directory not writable: try the next one
            except subprocess.CalledProcessError as exc:
                errors.append(exc.stderr.strip().splitlines()[-1] if exc.stderr.strip() else str(exc))
                break  # these flags do not work with this compiler: try the next set
    raise RuntimeError(f"could not build {prefix}: {'; '.join(errors) or 'no writable directory'}")


def load_c_function(library: str | os.PathLike[str], name: str, restype: Any, argtypes: Sequence[Any],
                    *, hold_gil: bool = False) -> Callable[..., Any]:
    """The C function ``name`` of the shared library at ``library``, with its ctypes result and argument
    types set (calls then check and convert their arguments).

    ``hold_gil``: load the library with ``ctypes.PyDLL``, whose calls keep the GIL, for code that one
    thread at a time may run (static scratch state); else with ``ctypes.CDLL``, whose calls release it.
    The function keeps its library loaded; loading a library twice maps it once.
    """
    lib = (ctypes.PyDLL if hold_gil else ctypes.CDLL)(os.fspath(library))
    fn = getattr(lib, name)
    fn.restype = restype
    fn.argtypes = list(argtypes)
    return fn


def function_address(fn: Any) -> int:
    """The address of a loaded C function (a :func:`load_c_function` result), for C code that calls it."""
    return ctypes.cast(fn, ctypes.c_void_p).value or 0


def load_exact(source: str, prefix: str, functions: Sequence[tuple[str, Any, Sequence[Any]]],
               what: str) -> tuple[Callable[..., Any], ...] | None:
    """The functions ``(name, restype, argtypes)`` of C ``source`` built with :data:`EXACT_FLAGS`, or
    None where no compiler works (logged as a warning naming ``what``: its numpy code then runs)."""
    try:
        lib = compile_library(source, prefix, flag_sets=EXACT_FLAGS)
    except RuntimeError as exc:
        logger.warning("could not compile %s (%s); using numpy", what, exc)
        return None
    return tuple(load_c_function(lib, name, restype, argtypes) for name, restype, argtypes in functions)
