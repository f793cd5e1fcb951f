"""The shared infrastructure (:mod:`wmr_infra`): C build cache and ctypes loading, the CasADi lock,
atomic files, and the former module names in ``formation_env`` that re-export them."""

import ctypes
import importlib
import sys
import threading

import pytest

from wmr_infra.casadi_lock import CASADI_LOCK, serialised
from wmr_infra.files import atomic_path, atomic_write_json, atomic_write_text
from wmr_infra.native import compile_library, load_c_function

SOURCE = "int add(int a, int b) { return a + b; }\nint twice(int a) { return 2 * a; }\n"


@pytest.fixture
def library(tmp_path, monkeypatch):
    """A tiny library built in a cache under ``tmp_path`` (skipped without a C compiler)."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    try:
        return compile_library(SOURCE, "infra_test", (("-O0",),))
    except RuntimeError as exc:
        pytest.skip(f"no working C compiler: {exc}")


def test_compile_library_caches_by_source_and_flags(library, tmp_path):
    assert library.parent == tmp_path / "cache" / "wmr-formation" and library.name.startswith("infra_test_")
    mtime = library.stat().st_mtime_ns
    assert compile_library(SOURCE, "infra_test", (("-O0",),)) == library  # cached: not rebuilt
    assert library.stat().st_mtime_ns == mtime
    assert compile_library(SOURCE, "infra_test", (("-O1",),)) != library


def test_compile_library_reports_source_that_does_not_compile(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    with pytest.raises(RuntimeError, match="could not build broken"):
        compile_library("this is not C", "broken", (("-O0",),))


def test_load_exact_gives_the_functions_or_none_with_a_warning(library, tmp_path, caplog):
    from wmr_infra.native import load_exact

    i = ctypes.c_int
    add, twice = load_exact(SOURCE, "infra_test", [("add", i, [i, i]), ("twice", i, [i])], "the test's code")
    assert add(2, 3) == 5 and twice(4) == 8
    with caplog.at_level("WARNING", logger="wmr_infra.native"):
        assert load_exact("this is not C", "broken", [("add", i, [i, i])], "the broken code") is None
    assert "could not compile the broken code" in caplog.text and "using numpy" in caplog.text


@pytest.mark.parametrize("hold_gil", [False, True])
def test_load_c_function_sets_the_types(library, hold_gil):
    add = load_c_function(library, "add", ctypes.c_int, [ctypes.c_int, ctypes.c_int], hold_gil=hold_gil)
    twice = load_c_function(str(library), "twice", ctypes.c_int, (ctypes.c_int,), hold_gil=hold_gil)
    assert add(2, 3) == 5 and twice(21) == 42
    with pytest.raises(ctypes.ArgumentError):
        add(1.5, 2)  # the argument types are checked
    with pytest.raises(AttributeError):
        load_c_function(library, "missing", ctypes.c_int, [])


def test_serialised_holds_the_casadi_lock():
    seen = []

    @serialised
    def probe(x):
        """Doc kept."""
        # an RLock held by this thread: another thread cannot take it
        other = threading.Thread(target=lambda: seen.append(CASADI_LOCK.acquire(blocking=False)))
        other.start()
        other.join()
        return x

    assert probe(3) == 3 and seen == [False] and probe.__doc__ == "Doc kept."


def test_atomic_writes_replace_whole_files_and_keep_permissions(tmp_path):
    path = atomic_write_text(tmp_path / "sub" / "a.txt", "one")
    path.chmod(0o600)
    atomic_write_json(path, {"k": [1, 2]})
    assert path.read_text() == '{\n  "k": [\n    1,\n    2\n  ]\n}\n' and path.stat().st_mode & 0o777 == 0o600
    with pytest.raises(ValueError), atomic_path(path) as tmp:
        tmp.write_text("half")
        raise ValueError
    assert path.read_text().startswith("{") and sorted(p.name for p in path.parent.iterdir()) == ["a.txt"]


@pytest.mark.parametrize(("old", "new", "names"), [
    ("formation_env.native", "wmr_infra.native",
     ["COMPILE_FLAGS", "available_cores", "compile_library", "default_threads", "load_c_function",
      "passive_openmp_waits", "resolve_threads"]),
    ("formation_env.casadi_lock", "wmr_infra.casadi_lock", ["CASADI_LOCK", "serialised"]),
])
def test_former_modules_warn_at_the_importer_and_re_export(old, new, names, monkeypatch):
    monkeypatch.delitem(sys.modules, old, raising=False)  # the warning is given when the module first loads
    with pytest.warns(DeprecationWarning, match=f"{old} is deprecated; use {new}") as rec:
        __import__(old)  # an import statement's call: the warning names this file
    shim = sys.modules[old]
    assert [w.filename for w in rec] == [__file__]
    target = importlib.import_module(new)
    assert sorted(shim.__all__) == sorted(names) and set(names) <= set(target.__all__)  # (the new may add names)
    assert all(getattr(shim, n) is getattr(target, n) for n in names)


def test_numpy_sum_c_adds_in_numpys_order(library):
    # the C snippet's sums against numpy's, bit for bit: every length up to 300 (sequential, eight
    # partial sums, halves), strided rows and columns, terms of very different scales, and -0 terms
    import numpy as np

    from wmr_infra.native import NUMPY_SUM_C, load_exact

    source = NUMPY_SUM_C + "double sum(const double* a, long long n, long long s) { return np_sum(a, n, s); }\n"
    p, i64 = ctypes.c_void_p, ctypes.c_longlong
    (c_sum,) = load_exact(source, "np_sum_test", [("sum", ctypes.c_double, [p, i64, i64])], "the sum")
    rng = np.random.default_rng(0)
    for n in range(0, 301):
        block = rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-8, 9, size=(n, 3))
        for column in range(3):  # a column: stride 3
            assert np.float64(c_sum(block[:, column:].ctypes.data, n, 3)).tobytes() == block[:, column].sum().tobytes()
        row = np.ascontiguousarray(block[:, 0])
        assert np.float64(c_sum(row.ctypes.data, n, 1)).tobytes() == row.sum().tobytes(), n
        zeros = np.full(max(n, 1), -0.0)
        assert np.float64(c_sum(zeros.ctypes.data, len(zeros), 1)).tobytes() == zeros.sum().tobytes(), n


def test_lane_function_gives_each_lane_the_scalar_bits(tmp_path, monkeypatch):
    """An SX function's lane code (arithmetic as vector operations; calls, comparisons and conditionals
    lane by lane) gives every lane the bits of CasADi's scalar code of the same function."""
    import casadi as ca
    import numpy as np

    from wmr_infra.lanes import LANE_FLAGS, lane_function, lane_type

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y")
    out = ca.vertcat(x[0] * y + 3.0, ca.sin(x[1]) / x[2], x[0] ** 2, -y, 1 / x[1], 2 * x[2] - 0.5,
                     ca.fmax(x[0], y), ca.if_else(x[0] < y, x[1], x[2]), ca.sqrt(ca.fabs(x[2])), ca.atan2(x[0], y),
                     ca.tanh(x[1]) * ca.exp(-x[0] ** 2))
    fn = ca.Function("f", [x, y], [out])
    gen = ca.CodeGenerator("f.c", {"with_header": False, "casadi_real": "double", "casadi_int": "long long int"})
    gen.add(fn)
    code = gen.dump()
    lanes, nout = 4, int(out.numel())
    vec = lane_type(lanes)
    driver = f"""
void run(const double* x, const double* y, double* out) {{  /* x (L, 3), y (L,), out (L, {nout}) */
  {vec} xl[3], yl[1], ol[{nout}];
  for (int l = 0; l < {lanes}; ++l) {{
    for (int k = 0; k < 3; ++k) xl[k][l] = x[3 * l + k];
    yl[0][l] = y[l];
  }}
  const {vec}* arg[2] = {{xl, yl}}; {vec}* res[1] = {{ol}};
  f_lanes(arg, res);
  for (int l = 0; l < {lanes}; ++l) for (int k = 0; k < {nout}; ++k) out[{nout} * l + k] = ol[k][l];
}}
"""
    try:
        path = compile_library(code + lane_function(fn, lanes) + driver, "lanes_test", LANE_FLAGS)
    except RuntimeError as exc:
        pytest.skip(f"no C compiler with vector types: {exc}")
    lib = ctypes.CDLL(str(path))
    lib.run.argtypes = [ctypes.c_void_p] * 3
    lib.f.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
    rng = np.random.default_rng(0)
    for _ in range(20):
        xs, ys = rng.normal(size=(lanes, 3)), rng.normal(size=lanes)
        xs[0, 0] = ys[0]  # a tie of the comparison
        got = np.zeros((lanes, nout))
        lib.run(xs.ctypes.data, ys.ctypes.data, got.ctypes.data)
        for lane in range(lanes):
            want, xi, yi = np.zeros(nout), np.ascontiguousarray(xs[lane]), np.array([ys[lane]])
            arg = (ctypes.c_void_p * 2)(xi.ctypes.data, yi.ctypes.data)
            res = (ctypes.c_void_p * 1)(want.ctypes.data)
            assert lib.f(arg, res, None, None, 0) == 0
            np.testing.assert_array_equal(got[lane], want)
            np.testing.assert_allclose(got[lane], np.asarray(fn(xi, yi)).ravel(), rtol=1e-15, atol=0)
    with pytest.raises(ValueError, match="not an SX function"):
        mx = ca.MX.sym("m")
        lane_function(ca.Function("g", [mx], [2 * mx]), lanes)
