"""The register tape (cbfkit.tape): bit-identical to the generated Python function, or refused."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp

import cbfkit
from cbfkit import codegen, tape

x, y, z = sp.symbols("x y z", real=True)
p = sp.symbols("p", positive=True)

#: expressions over (x, y, z) with parameter p, covering every construct the printer writes
EXPRS = [
    x**2 + 3 * y * z - 0.5,
    (x - 1.5) ** 3 / (1 + y**2),
    sp.sin(x) * sp.cos(y) + sp.tan(z / 4),
    sp.exp(-(x**2)) * sp.log(2 + y**2) + sp.sqrt(1 + z**2),
    sp.atan2(y, x) + sp.atan(z) + sp.tanh(x * y),
    sp.Abs(x - y) + sp.Min(x, y, 0.3) - sp.Max(z, x),
    p * (1 + x**2) ** p + sp.pi * z,
    sp.asinh(x) + sp.sinh(y) * sp.cosh(z) + sp.erf(x),
    1 / (x**2 + y**2 + 1) ** sp.Rational(3, 2),
    -x * y * z + 7,
]


def _compiled(exprs, cse=True):
    fn = codegen.compile_scalar(exprs, [[x, y, z], [p]], cse=cse, constant=1)
    return fn, fn.prepare([1.7])


def _run(tp: tape.Tape, consts, point) -> np.ndarray:
    regs = tp.init.copy()
    regs[list(tp.arg_regs[1])] = consts
    out = np.full(len(tp.out_regs), np.nan)
    low = tape.run(
        tp.ops,
        regs,
        np.asarray(point, dtype=float),
        np.array(tp.arg_regs[0], dtype=np.int64),
        np.array(tp.out_regs, dtype=np.int64),
        np.arange(len(tp.out_regs), dtype=np.int64),
        out,
        np.arange(len(tp.out_regs), dtype=np.int64),
    )
    if not math.isnan(low):
        assert low == out.min()
    return out


@pytest.mark.parametrize("cse", [True, False])
def test_tape_equals_the_python_function_bit_for_bit(cse):
    fn, consts = _compiled(EXPRS, cse)
    tp = tape.translate(fn.__cbfkit_source__, [3, len(consts)])
    rng = np.random.default_rng(5)
    for _ in range(300):
        point = rng.uniform(-3, 3, 3)
        ref = np.array(fn(point.tolist(), consts))
        np.testing.assert_array_equal(_run(tp, consts, point), ref)


def test_conditional_min_max_follow_python_order_with_ties():
    fn, consts = _compiled([sp.Min(x, y), sp.Max(x, y, z), sp.Min(x, 2.0)])
    tp = tape.translate(fn.__cbfkit_source__)
    for point in ([1.0, 1.0, 1.0], [0.0, -0.0, 0.0], [2.0, 2.0, 5.0], [-1.0, 3.0, -4.0]):
        ref = fn(point, consts)
        got = _run(tp, consts, point)
        assert [math.copysign(1, v) for v in got] == [math.copysign(1, v) for v in ref]
        np.testing.assert_array_equal(got, ref)


def test_a_negative_base_to_a_real_power_is_nan_not_pythons_complex_number():
    fn, consts = _compiled([x**p])
    tp = tape.translate(fn.__cbfkit_source__)
    assert isinstance(fn([-2.0, 0.0, 0.0], consts)[0], complex)
    assert math.isnan(float(_run(tp, consts, [-2.0, 0.0, 0.0])[0]))
    assert _run(tp, consts, [2.0, 0.0, 0.0])[0] == fn([2.0, 0.0, 0.0], consts)[0]


def test_domain_errors_become_nan_where_python_raises():
    fn, consts = _compiled([1 / x, sp.sqrt(y), sp.log(z)])
    tp = tape.translate(fn.__cbfkit_source__)
    for point in ([0.0, 1.0, 1.0], [1.0, -1.0, 1.0], [1.0, 1.0, 0.0]):
        with pytest.raises((ZeroDivisionError, ValueError)):
            fn(point, consts)
        assert np.isnan(_run(tp, consts, point)).sum() == 1


def test_constructs_outside_the_tape_are_refused():
    with pytest.raises(tape.TapeError, match=r"math\.fmod"):
        tape.translate("def f(_g0):\n    _a0_0, = _g0\n    return (math.fmod(_a0_0, 2.0),)\n")
    with pytest.raises(tape.TapeError, match="construct"):
        tape.translate("def f(_g0):\n    _a0_0, = _g0\n    return ([_a0_0][0],)\n")
    with pytest.raises(tape.TapeError, match="unknown name"):
        tape.translate("def f(_g0):\n    _a0_0, = _g0\n    return (_b,)\n")
    with pytest.raises(tape.TapeError, match="argument group sizes"):
        tape.translate("def f(_g0):\n    _a0_0, = _g0\n    return (_a0_0,)\n", [2])


def _double_integrator_filter(solver: str, barrier) -> cbfkit.SafetyFilter:
    px, py, vx, vy = sp.symbols("px py vx vy", real=True)
    ux, uy = sp.symbols("ux uy", real=True)
    system = cbfkit.ControlAffineSystem(
        [px, py, vx, vy], [ux, uy], f=[vx, vy, 0, 0], g=[[0, 0], [0, 0], [1, 0], [0, 1]]
    )
    b = barrier(px, py, vx, vy)
    return cbfkit.SafetyFilter(
        system, [cbfkit.Barrier(b, alpha=[1.0, 1.0], name="b")], nominal=[-px, -py], solver=solver
    )


def test_qp_filters_run_their_rows_on_the_tape_and_agree_with_the_python_rows():
    flt = _double_integrator_filter("daqp", lambda px, py, vx, vy: (px - 1) ** 2 + py**2 - 0.25)
    assert flt._rows.tape is not None
    rng = np.random.default_rng(2)
    for _ in range(100):
        state = rng.uniform(-2, 2, 4)
        flt._rows.run(state, state.tolist())
        via_tape = flt._rows.flat.copy()
        flt._rows.evaluate(state.tolist())
        np.testing.assert_array_equal(flt._rows.flat, via_tape)


def test_non_finite_rows_on_the_tape_raise_the_python_functions_error():
    flt = _double_integrator_filter("daqp", lambda px, py, vx, vy: 1 / px - 0.5)
    with pytest.raises(cbfkit.DimensionError, match=r"not finite at x = .*ZeroDivisionError"):
        flt.solve(np.array([0.0, 0.0, 1.0, 0.0]))


def test_the_one_input_exact_path_has_no_tape():
    s = sp.Symbol("s", real=True)
    u = sp.Symbol("u", real=True)
    system = cbfkit.ControlAffineSystem([s], [u], f=[0], g=[[1]])
    flt = cbfkit.SafetyFilter(system, [cbfkit.Barrier(1 - s, alpha=1.0)], nominal=[1.0])
    assert flt.solver == "interval" and flt._rows.tape is None
