"""The shared field checks of :mod:`formation_env.numbers`: accepted edge cases and the one wording."""

from __future__ import annotations

import re

import numpy as np
import pytest

from formation_env.numbers import check_array, check_choice, check_int, check_range, check_real

NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize("value", [0, 1, -2, 2.5, np.float32(1.5), np.int64(3), np.float64(-0.5)])
def test_check_real_accepts_numbers(value: object) -> None:
    out = check_real("Owner", "x", value)
    assert type(out) is float and out == float(value)


@pytest.mark.parametrize("value", [NAN, INF, -INF, True, False, np.bool_(True), "1.0", b"1", None, [1.0],
                                   1 + 2j, 10 ** 400])
def test_check_real_rejects_non_numbers(value: object) -> None:
    with pytest.raises(ValueError, match=r"^Owner\.x must be a finite number, got "):
        check_real("Owner", "x", value)


@pytest.mark.parametrize(("kwargs", "requirement", "rejected", "accepted"), [
    (dict(positive=True), "a positive finite number", [0, 0.0, -1, NAN, INF, True], [1e-300, np.int8(2)]),
    (dict(non_negative=True), "a non-negative finite number", [-1e-300, -1, NAN, INF, False], [0, 0.0, 3]),
    (dict(finite=False), "a number", [NAN, True, "inf"], [INF, -INF, 0]),
    (dict(positive=True, finite=False), "a positive number", [0, -INF, NAN], [INF, 1]),
])
def test_check_real_bounds(kwargs: dict, requirement: str, rejected: list, accepted: list) -> None:
    for value in accepted:
        assert check_real("Owner", "x", value, **kwargs) == float(value)
    for value in rejected:
        with pytest.raises(ValueError, match=f"^Owner\\.x must be {requirement}, got {re.escape(repr(value))}$"):
            check_real("Owner", "x", value, **kwargs)


def test_wording_without_owner_and_long_values_cut() -> None:
    with pytest.raises(ValueError, match=r"^dt must be a positive finite number, got -0\.1$"):
        check_real(None, "dt", -0.1, positive=True)
    with pytest.raises(ValueError, match=r"got 10{199}… \(401 characters\)$"):
        check_real("Owner", "x", 10 ** 400)


def test_check_range() -> None:
    assert check_range("W", "g", 0, 0.0, 1.0, high_open=True) == 0.0
    assert check_range("W", "g", np.float32(1.0), 0.0, 1.0) == 1.0
    for value in (1.0, -0.1, NAN, INF, True, "0.5"):
        pattern = rf"^W\.g must be a finite number in \[0, 1\), got {re.escape(repr(value))}$"
        with pytest.raises(ValueError, match=pattern):
            check_range("W", "g", value, 0.0, 1.0, high_open=True)
    with pytest.raises(ValueError, match=r"^W\.g must be a finite number in \(0, 1\], got 0$"):
        check_range("W", "g", 0, 0.0, 1.0, low_open=True)


@pytest.mark.parametrize("value", [2, 10, np.int64(2), np.uint8(7)])
def test_check_int_accepts(value: object) -> None:
    out = check_int("Owner", "n", value, 2)
    assert type(out) is int and out == int(value)


@pytest.mark.parametrize("value", [1, 0, -3, 2.0, 2.5, NAN, INF, True, np.bool_(True), "3", None])
def test_check_int_rejects(value: object) -> None:
    with pytest.raises(ValueError, match=rf"^Owner\.n must be an integer >= 2, got {re.escape(repr(value))}$"):
        check_int("Owner", "n", value, 2)


def test_check_choice() -> None:
    assert check_choice("Owner", "shape", "line", ("line", "wedge")) == "line"
    for value in ("hexagon", "", "Line", 0, True, None, ["line"]):
        with pytest.raises(ValueError, match=rf"^Owner\.shape must be one of 'line', 'wedge', "
                                             rf"got {re.escape(repr(value))}$"):
            check_choice("Owner", "shape", value, ("line", "wedge"))


def test_check_array() -> None:
    arr = check_array("S", "offsets", [[0, 1], [2, 3]], (None, 2))
    assert arr.dtype == np.float64 and arr.shape == (2, 2)
    assert np.isnan(check_array("S", "v", [NAN], (1,), finite=False)).all()
    with pytest.raises(ValueError, match=r"^S\.offsets must be a finite real array of shape n×2 \(rows\), "
                                         r"got \[\[0, 1, 2\]\] \(shape \(1, 3\)\)$"):
        check_array("S", "offsets", [[0, 1, 2]], (None, 2), hint=" (rows)")
    with pytest.raises(ValueError, match=r"^S\.offsets must be a finite real array of shape n×2, "
                                         r"got \[\[0, nan\]\] \(NaN or inf\)$"):
        check_array("S", "offsets", [[0, NAN]], (None, 2))
    for value in ([[True, 0.0]], "ab", [[1, "x"]]):
        with pytest.raises(ValueError, match=r"^S\.offsets must be real numbers"):
            check_array("S", "offsets", value, (None, 2))
