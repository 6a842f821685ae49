"""chained_env.lanes: every operation on eight lanes gives, lane by lane, the bits of the same
operation on one float in compiled code (NaN, infinities, signed zeros and subnormals included)."""

from __future__ import annotations

import numpy as np
import pytest

from chained_env.jit import AVAILABLE
from tests.expert_trajectories import same_bits

pytestmark = pytest.mark.skipif(not AVAILABLE, reason="numba not installed")

SPECIAL = (0.0, -0.0, np.inf, -np.inf, np.nan, 5e-324, -2.2e-308, 1.7e308, 1.0, -1.0, 0.5, 3.0)


def _operands(n=4096, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal(n) * 10.0 ** rng.integers(-5, 5, n)
    y = rng.standard_normal(n) * 10.0 ** rng.integers(-5, 5, n)
    # every pair of special values, and ties (x == y) for the comparisons and min/max
    s = np.array(SPECIAL)
    a, b = np.meshgrid(s, s)
    k = a.size
    x[:k], y[:k] = a.ravel(), b.ravel()
    x[k:k + 64] = y[k:k + 64]
    return x, y


def _kernels():
    import numba

    from chained_env import lanes as L

    def ops(a, b):
        """The operations under test, on two floats or two lane values, as a tuple of floats/lanes."""
        m = a < b
        return (
            a + b, a - b, a * b, a / b, a + 2.5, 2.5 - b, a * 3.0, 1.0 / b, -a,
            np.abs(a), np.sqrt(a), np.sign(a), np.minimum(a, b), np.maximum(a, b), np.minimum(a, 0.0),
            np.maximum(0.0, b),
            _f(m), _f(a <= b), _f(a > b), _f(a >= b), _f(a == b), _f(np.isfinite(a)),
            _f(m & (a > 0.0)), _f(m | (b < 0.0)), _f(m | True), _f(~m), _sel(m, a, b), _sel(m, a, 7.0),
        )

    def _sel(c, a, b):  # a two-way select: on floats, and on lanes
        pass

    def _f(mask):  # a mask as 1.0 / 0.0
        pass

    @numba.extending.overload(_sel)
    def _sel_impl(c, a, b):
        if isinstance(c, L.Mask8) or isinstance(a, L.F64x8) or isinstance(b, L.F64x8):
            return lambda c, a, b: L.select(c, a, b)
        return lambda c, a, b: a if c else b

    @numba.extending.overload(_f)
    def _f_impl(mask):
        if isinstance(mask, L.Mask8):
            return lambda mask: L.select(mask, 1.0, 0.0)
        return lambda mask: 1.0 if mask else 0.0

    ops = numba.extending.register_jitable(ops)

    @numba.njit(error_model="numpy")
    def scalar(x, y, out):
        for i in range(x.shape[0]):
            r = ops(x[i], y[i])
            for j in range(len(r)):
                out[j, i] = r[j]

    @numba.njit(error_model="numpy")
    def eight(x, y, out):
        for i in range(0, x.shape[0], 8):
            a = L.pack(x[i], x[i + 1], x[i + 2], x[i + 3], x[i + 4], x[i + 5], x[i + 6], x[i + 7])
            b = L.pack(y[i], y[i + 1], y[i + 2], y[i + 3], y[i + 4], y[i + 5], y[i + 6], y[i + 7])
            r = ops(a, b)
            for j in range(len(r)):
                for k in range(8):
                    out[j, i + k] = L.lane(r[j], k)

    @numba.njit(error_model="numpy")
    def reductions(x):
        out = np.empty((x.shape[0] // 8, 2), dtype=np.bool_)
        for i in range(0, x.shape[0], 8):
            m = L.pack(x[i], x[i + 1], x[i + 2], x[i + 3], x[i + 4], x[i + 5], x[i + 6], x[i + 7]) > 0.0
            out[i // 8, 0], out[i // 8, 1] = L.any_lane(m), L.all_lanes(m)
        return out

    return scalar, eight, reductions


def test_lane_operations_equal_float_operations_bitwise():
    scalar, eight, reductions = _kernels()
    x, y = _operands()
    n_ops = 28
    s, v = np.empty((n_ops, x.size)), np.empty((n_ops, x.size))
    scalar(x, y, s)
    eight(x, y, v)
    for j in range(n_ops):
        assert same_bits(v[j], s[j]), j
    # the float meaning is numpy's (on the ops numpy has), so the lanes equal numpy too
    with np.errstate(all="ignore"):
        for j, ref in enumerate([x + y, x - y, x * y, x / y]):
            assert same_bits(s[j], ref), j
        # (min/max: the same values; which zero a tie of -0.0 and 0.0 gives is numba's choice, not
        # always numpy's SIMD loops', so the compiled meaning is the one compared above)
        for j, ref in ((12, np.minimum(x, y)), (13, np.maximum(x, y))):
            assert np.array_equal(s[j], ref, equal_nan=True), j
        assert same_bits(s[10], np.sqrt(x))
    m = (x > 0.0).reshape(-1, 8)
    assert np.array_equal(reductions(x), np.stack([m.any(1), m.all(1)], axis=1))


def test_scalars_unify_with_lanes_in_a_branch():
    """``a if flag else b`` with one lane value and one float: the float is broadcast."""
    import numba

    from chained_env import lanes as L

    @numba.njit(error_model="numpy")
    def f(flag, x):
        v = L.pack(x, x + 1.0, x + 2.0, x + 3.0, x + 4.0, x + 5.0, x + 6.0, x + 7.0)
        r = v if flag else 5.0
        return L.lane(r, 0), L.lane(r, 7)

    assert f(True, 1.0) == (1.0, 8.0)
    assert f(False, 1.0) == (5.0, 5.0)
