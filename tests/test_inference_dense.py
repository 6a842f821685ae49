"""``train.inference.dense``: every output summed in one fixed order, the same bits on every path.

The learned policies' actions go through it (every linear layer of a float64 actor), and the
closed loops amplify last-bit differences (docs/precision.md: up to 3% in the published metrics
when the order changed), so the order is the contract: ``(((0 + x_0 W_0) + x_1 W_1) + ...) + b``,
an IEEE product and sum per input, whatever the backend, the batch or the stacking.
"""

from __future__ import annotations

import numpy as np
import pytest

from train.inference import NumpyActor, StackedActor, dense, stack_actors


def _by_hand(x: np.ndarray, W: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The stated order on Python floats (IEEE doubles), one output at a time."""
    k, n, n_in = x.shape
    out = np.empty((k, n, W.shape[2]))
    for j in range(k):
        for r in range(n):
            for o in range(W.shape[2]):
                acc = 0.0
                for i in range(n_in):
                    acc += float(x[j, r, i]) * float(W[j, i, o])
                out[j, r, o] = acc + float(b[j, o])
    return out


def _inputs(rng, k, n, n_in, n_out, specials=False):
    x = rng.standard_normal((k, n, n_in)) * rng.choice([1e-3, 1.0, 1e3], (k, n, 1))
    W = rng.standard_normal((k, n_in, n_out)).astype(np.float32)
    b = rng.standard_normal((k, n_out)).astype(np.float32).astype(np.float64)
    if specials and x.size >= 6:
        flat = x.reshape(-1)
        flat[:6] = [np.nan, np.inf, -np.inf, -0.0, 5e-324, 1e308]
    return x, W, b


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("shape", [(1, 1, 1, 1), (1, 3, 33, 256), (5, 3, 23, 7), (2, 4, 9, 2), (3, 0, 4, 5), (1, 2, 0, 3)])
def test_the_order_is_the_stated_one_on_both_backends(backend, shape):
    if backend == "numba":
        pytest.importorskip("numba")
    rng = np.random.default_rng(sum(shape))
    for specials in (False, True):
        x, W, b = _inputs(rng, *shape, specials=specials)
        with np.errstate(all="ignore"):
            want = _by_hand(x, W, b)
            got = dense(x, W, b, backend)
        assert got.dtype == np.float64 and got.shape == want.shape
        np.testing.assert_array_equal(got, want)  # (NaN where NaN: array_equal semantics of the testing helper)
        real = ~np.isnan(want)  # (a NaN's sign may differ where two NaNs meet in one sum: LLVM may swap the operands)
        assert np.array_equal(np.signbit(got)[real], np.signbit(want)[real])
        # float32 weights are read exactly: the same as their float64 values
        np.testing.assert_array_equal(dense(x, W.astype(np.float64), b, backend), got)


def test_another_order_differs_in_last_bits():
    """The test above can fail: the same sums in another order (here the inputs reversed, as a
    blocked BLAS kernel would reorder them) differ in last bits."""
    rng = np.random.default_rng(0)
    x, W, b = _inputs(rng, 1, 64, 256, 256)
    reversed_order = dense(x[:, :, ::-1], W[:, ::-1, :], b, "numpy")
    assert not np.array_equal(dense(x, W, b, "numpy"), reversed_order)
    np.testing.assert_allclose(dense(x, W, b, "numpy"), reversed_order, rtol=1e-12, atol=1e-9)


def test_a_stacked_family_gives_each_actor_its_own_bits():
    rng = np.random.default_rng(3)
    low, high = -np.ones(2), np.ones(2)
    actors = []
    for _ in range(4):
        layers = [("linear", rng.standard_normal((11, 16)).astype(np.float32).astype(np.float64), rng.standard_normal(16)),
                  ("relu", 0.0),
                  ("linear", rng.standard_normal((16, 2)).astype(np.float32).astype(np.float64), rng.standard_normal(2))]
        actors.append(NumpyActor(layers, True, low, high))
    stacked = stack_actors(actors)
    assert isinstance(stacked, StackedActor)
    feats = rng.standard_normal((4 * 3, 11))
    alone = np.concatenate([a(feats[3 * j:3 * j + 3]) for j, a in enumerate(actors)])
    np.testing.assert_array_equal(stacked(feats), alone)
    for a in actors:  # and the numpy path gives the same bits
        a.backend = "numpy"
    np.testing.assert_array_equal(np.concatenate([a(feats[3 * j:3 * j + 3]) for j, a in enumerate(actors)]), alone)
