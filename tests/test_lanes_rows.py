"""SX functions compiled in lanes, one pointer per lane (wmr_infra.lanes.row_lane_function), against
CasADi's own evaluation, bit for bit."""

from __future__ import annotations

import ctypes

import casadi as ca
import numpy as np
import pytest

from wmr_infra import lanes as lane_code
from wmr_infra.lanes import LANE_HEADER, row_lane_function
from wmr_infra.native import compile_library


def _function() -> ca.Function:
    """Every operation the lanes know, on inputs x (3) and y (2); two outputs."""
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2)
    a, b, c, p, q = x[0], x[1], x[2], y[0], y[1]
    pos = ca.fabs(b) + 0.5
    e = [a + b, a - q, a * c, a / p, -a, a * a, 2 * b, 1 / q, ca.sin(a), ca.cos(b), ca.tan(c / 4), ca.tanh(p),
         ca.sinh(c / 3), ca.cosh(c / 3), ca.asin(ca.tanh(a)), ca.acos(ca.tanh(b)), ca.atan(c), ca.exp(p / 4),
         ca.expm1(q / 4), ca.log(pos), ca.log1p(pos), ca.sqrt(pos), ca.fabs(q), ca.floor(c), ca.ceil(c), ca.erf(p),
         ca.logic_not(a), ca.sign(b), ca.atan2(a, b), ca.fmax(a, b), ca.fmin(p, q), ca.power(pos, c / 2),
         ca.fmod(c, 1.5), ca.copysign(a, q), ca.hypot(p, q), a < b, a <= b, a == b, a != p, ca.logic_and(a, q),
         ca.logic_or(b, p), ca.if_else(a < p, b, q), 3.25 + 0 * a, ca.inf + 0 * a, a + np.pi]
    return ca.Function("f", [x, y], [ca.cse(ca.vertcat(*e)), ca.vertcat(a * q + 1)])


def _run(f, lanes, inputs, placement=None, alias=False):
    """Outputs of f's lane code for the inputs [lanes, ...] of each argument (each lane's outputs written
    into its own input rows when ``alias``)."""
    n_out = [f.nnz_out(j) for j in range(f.n_out())]
    src = LANE_HEADER + row_lane_function(f, "g", lanes, placement) + \
        "void run(const double* const* arg, double* const* res) { g(arg, res); }\n"
    lib = ctypes.CDLL(str(compile_library(src, "test_lanes", (("-O2", "-ffp-contract=off"),))))
    ins = [np.ascontiguousarray(v, dtype=np.float64).copy() for v in inputs]
    if alias:  # each output into a buffer big enough, which is also the input's
        outs = [np.zeros((lanes, max(m, ins[j].shape[1]))) for j, m in enumerate(n_out)]
        for j, o in enumerate(outs):
            o[:, :ins[j].shape[1]] = ins[j]
            ins[j] = o
    else:
        outs = [np.full((lanes, max(m, 1) + 3), -7.0) for m in n_out]
    ptr = ctypes.c_void_p
    arg = (ptr * (len(ins) * lanes))(*[v[lane].ctypes.data for v in ins for lane in range(lanes)])
    res = (ptr * (len(outs) * lanes))(*[o[lane].ctypes.data for o in outs for lane in range(lanes)])
    lib.run(arg, res)
    return outs


def _same_bits(a, b):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    both_nan = np.isnan(a) & np.isnan(b)
    return bool(np.all(both_nan | (a.view(np.int64) == b.view(np.int64)) | ((a == 0) & (b == 0))))


@pytest.mark.parametrize("lanes", [1, 2, 4])
def test_lanes_give_casadis_values_bit_for_bit(lanes):
    f = _function()
    known = set().union(*(getattr(lane_code, t) for t in ("_VECTOR_BINARY", "_VECTOR_UNARY", "_LANE_UNARY",
                                                         "_LANE_BINARY")))
    assert known - {f.instruction_id(k) for k in range(f.n_instructions())} <= {ca.OP_ASSIGN}  # all tested
    rng = np.random.default_rng(lanes)
    x, y = rng.normal(size=(lanes, 3)) * 2, rng.normal(size=(lanes, 2))
    x[0, :2] = 0.0  # zeros: sign, comparisons, not
    if lanes > 1:  # non-finite values go through every operation as in CasADi
        x[1, 0], y[1, 1] = np.nan, np.inf
    out, out2 = _run(f, lanes, [x, y])
    for lane in range(lanes):
        r, r2 = (np.array(v).ravel() for v in f(x[lane], y[lane]))
        assert _same_bits(out[lane, :r.size], r), np.flatnonzero(out[lane, :r.size] != r)
        assert _same_bits(out2[lane, :1], r2)
        assert (out[lane, r.size:] == -7.0).all()  # nothing written beyond the outputs


def test_outputs_can_go_to_chosen_places_of_their_inputs_buffers():
    x, y = ca.SX.sym("x", 4), ca.SX.sym("y", 2)
    f = ca.Function("f", [x, y], [ca.vertcat(x[3] * y[0], x[0] + x[1], x[2] - x[3]), ca.vertcat(y[1] * x[0])])
    X = np.array([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]])
    Y = np.array([[0.5, -1.0], [2.0, 3.0]])
    placed, _ = _run(f, 2, [X, Y], placement=[[3, 0, 2], None], alias=True)
    for lane in range(2):  # outputs read the inputs as they were, then overwrite them in place
        x0 = X[lane]
        np.testing.assert_array_equal(placed[lane], [x0[0] + x0[1], x0[1], x0[2] - x0[3], x0[3] * Y[lane, 0]])


def test_bad_requests_are_refused():
    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], [ca.erfinv(x[0]) + x[1]])
    with pytest.raises(ValueError, match="no lane form"):
        row_lane_function(f, "g", 2)
    with pytest.raises(ValueError, match="lanes"):
        row_lane_function(ca.Function("h", [x], [x[0]]), "g", 3)
    with pytest.raises(ValueError, match="placement"):
        row_lane_function(ca.Function("h", [x], [x]), "g", 2, placement=[[0]])
    with pytest.raises(ValueError, match="not an SX function"):
        mx = ca.MX.sym("m", 2)
        row_lane_function(ca.Function("m", [mx], [mx[0]]), "g", 2)
