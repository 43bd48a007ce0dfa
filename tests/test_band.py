"""`rhjax.linalg.band`: LAPACK's band LU as two pure custom calls (native on a CPU, a callback elsewhere).

Checked against a dense solve on scrambled banded matrices (the RCM layout must find the band again), against the
host routines the fallback uses, under `vmap` and with broadcast factors; a singular matrix gives NaN, not an
exception inside the program; a new matrix of the same layout compiles nothing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rhjax.linalg import band
from rhjax.linalg.band import BandLayout, band_factor, band_solve
from test_rop_fast import _EVENTS, count_compiles


def _scrambled_band(n=60, kl=4, ku=3, seed=0):
    """A random matrix with bandwidths (kl, ku) in a hidden ordering, its rows and columns scrambled."""
    rng = np.random.default_rng(seed)
    A = np.zeros((n, n))
    for d in range(-kl, ku + 1):
        A += np.diag(rng.standard_normal(n - abs(d)), d)
    A += 3.0 * np.diag(np.sign(np.diag(A)) + (np.diag(A) == 0))  # well conditioned, pivoting still happens
    p = rng.permutation(n)
    return A[np.ix_(p, p)]


def _packed(A, layout):
    rows, cols = np.nonzero(A)
    ab = np.zeros(layout.n * layout.ldab)
    ab[layout.places(rows, cols)] = A[rows, cols]
    return ab.reshape(layout.n, layout.ldab)


def _layout(A):
    rows, cols = np.nonzero(A)
    return BandLayout.from_pattern(rows, cols, A.shape[0])


def test_layout_recovers_the_band_and_refuses_entries_outside_it():
    A = _scrambled_band()
    lay = _layout(A)
    assert lay.kl <= 8 and lay.ku <= 8  # RCM finds a band near the hidden one (4, 3), not the scrambled 59
    assert lay.ldab == 2 * lay.kl + lay.ku + 1 and lay.flops == lay.n * lay.kl * (lay.kl + lay.ku)
    assert _layout(A) == lay and hash(_layout(A)) == hash(lay)  # equal by value: a static field compiles once
    i, j = lay.perm[0], lay.perm[-1]  # the two ends of the ordering: far outside any narrow band
    with pytest.raises(ValueError, match="outside the band"):
        lay.places([i], [j])


@pytest.mark.parametrize("native", [True, False])
def test_factor_and_solve_equal_a_dense_solve(native, monkeypatch):
    if not native:
        monkeypatch.setattr(band, "_native", lambda: False)  # the pure_callback with scipy's wrappers
    else:
        assert band.native_available()
    A = _scrambled_band()
    lay = _layout(A)
    Ap = A[np.ix_(lay.perm, lay.perm)]  # the matrix in the layout's ordering
    b = np.random.default_rng(3).standard_normal(lay.n)
    lu, piv = jax.jit(lambda ab: band_factor(ab, lay))(_packed(A, lay))
    x = np.asarray(jax.jit(lambda lu, piv, b: band_solve(lu, piv, b, lay))(lu, piv, b))
    np.testing.assert_allclose(x, np.linalg.solve(Ap, b), rtol=1e-12, atol=1e-12)
    # the same factors as the host routine (both are LAPACK's gbtrf)
    lu_h, piv_h = band._factor_host(_packed(A, lay), lay.kl, lay.ku)
    np.testing.assert_array_equal(np.asarray(piv), piv_h)
    np.testing.assert_allclose(np.asarray(lu), lu_h, rtol=1e-14, atol=1e-14)


def test_batches_broadcast_factors_and_singular_members():
    A = _scrambled_band()
    lay = _layout(A)
    Ap = A[np.ix_(lay.perm, lay.perm)]
    rng = np.random.default_rng(4)
    shifts = np.array([0.0, 0.5, -0.7])
    abs_ = np.stack([_packed(A + s * np.eye(lay.n), lay) for s in shifts])
    bs = rng.standard_normal((3, lay.n))

    @jax.jit
    def batched(abs_, bs):
        lu, piv = jax.vmap(lambda ab: band_factor(ab, lay))(abs_)
        return jax.vmap(lambda lu, piv, b: band_solve(lu, piv, b, lay))(lu, piv, bs), lu, piv

    xs, lu, piv = batched(abs_, bs)
    for k, s in enumerate(shifts):
        np.testing.assert_allclose(np.asarray(xs[k]), np.linalg.solve(Ap + s * np.eye(lay.n), bs[k]), rtol=1e-11,
                                   atol=1e-11)
    # one factorisation, a batch of right-hand sides (the factors broadcast; also with leading axes, no vmap)
    x2 = jax.vmap(lambda b: band_solve(lu[1], piv[1], b, lay))(bs)
    np.testing.assert_allclose(np.asarray(x2), np.linalg.solve(Ap + 0.5 * np.eye(lay.n), bs.T).T, rtol=1e-11,
                               atol=1e-11)
    np.testing.assert_allclose(np.asarray(band_solve(lu[1], piv[1], bs, lay)), np.asarray(x2), rtol=0, atol=0)
    # an exactly singular member: its factors and solves are NaN, the others untouched
    sing = abs_.copy()
    sing[2] = 0.0
    xs2, _, _ = batched(sing, bs)
    assert np.all(np.isnan(np.asarray(xs2[2]))) and np.all(np.isfinite(np.asarray(xs2[:2])))
    np.testing.assert_array_equal(np.asarray(xs2[:2]), np.asarray(xs[:2]))


def test_a_new_matrix_or_a_new_layout_object_compiles_nothing():
    A = _scrambled_band(seed=5)

    @jax.jit
    def run(ab, b):
        lu, piv = band_factor(ab, _layout(A))
        return band_solve(lu, piv, b, _layout(A))

    lay = _layout(A)
    b = np.ones(lay.n)
    run(_packed(A, lay), b)
    with count_compiles() as n:
        x = run(_packed(A + np.eye(lay.n) * 0.1, lay), b)
    assert np.all(np.isfinite(np.asarray(x))) and n == {e: 0 for e in _EVENTS}, n


def test_wrong_shapes_are_refused_before_anything_runs():
    """The native calls trust the layout's sizes, so every shape is checked first (a transposed `ab`, scipy's
    `(ldab, n)`, would hold as many values and give wrong factors)."""
    A = _scrambled_band()
    lay = _layout(A)
    ab = _packed(A, lay)
    with pytest.raises(ValueError, match="'ab'"):
        band_factor(ab.T, lay)
    with pytest.raises(ValueError, match="'ab'"):
        band_factor(ab[:, :-1], lay)
    lu, piv = band_factor(ab, lay)
    with pytest.raises(ValueError, match="'b'"):
        band_solve(lu, piv, np.ones(lay.n + 1), lay)
    with pytest.raises(ValueError, match="'piv'"):
        band_solve(lu, piv[:-1], np.ones(lay.n), lay)
    # 64-bit pivots are cast, not read as pairs of 32-bit ones; batched factors serve one right-hand side
    b = np.random.default_rng(6).standard_normal(lay.n)
    x = band_solve(lu, piv.astype(np.int64), b, lay)
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(A[np.ix_(lay.perm, lay.perm)], b), rtol=1e-12,
                               atol=1e-12)
    xs = band_solve(jnp.stack([lu, lu]), jnp.stack([piv, piv]), b, lay)
    assert xs.shape == (2, lay.n) and np.array_equal(np.asarray(xs[0]), np.asarray(x))


def test_the_native_path_proves_itself_and_the_fallback_warns(monkeypatch, caplog):
    """`native_available` runs a small factor + solve against numpy; a failure anywhere in it (here the kernels'
    import) turns the native path off with a warning, and band solves still come out right."""
    assert band.native_available()
    band._self_test()  # what `_native()` ran once
    import builtins

    real_import = builtins.__import__

    def no_kernels(name, *args, **kwargs):
        if name.endswith("_band_kernels") or (args[2:3] and args[2] and "_band_kernels" in args[2]):
            raise ImportError("no numba here")
        return real_import(name, *args, **kwargs)

    band._reset_native()
    try:
        monkeypatch.setattr(builtins, "__import__", no_kernels)
        with caplog.at_level("WARNING", logger="rhjax.linalg.band"):
            assert band._native() is False
        assert "native band LU is unavailable" in caplog.text
        monkeypatch.setattr(builtins, "__import__", real_import)
        A = _scrambled_band(seed=7)
        lay = _layout(A)
        b = np.ones(lay.n)
        lu, piv = band_factor(_packed(A, lay), lay)
        np.testing.assert_allclose(np.asarray(band_solve(lu, piv, b, lay)),
                                   np.linalg.solve(A[np.ix_(lay.perm, lay.perm)], b), rtol=1e-12, atol=1e-12)
    finally:
        band._reset_native()
        assert band._native() is True  # registered again for the rest of the session


def test_the_native_path_is_found_when_first_asked_inside_a_trace():
    """The first band solve of a process is usually met while another program is traced: the self-test must still
    run (eagerly), not fail on tracers and turn the native path off."""
    band._reset_native()
    seen = []

    @jax.jit
    def f(x):
        seen.append(band.native_available())
        return x + 1.0

    try:
        f(1.0)
        assert seen == [True]
    finally:
        band._reset_native()
        assert band._native() is True


def test_native_targets_load_once_warn_once_and_fall_back(caplog):
    """`rhjax.linalg.native.NativeTargets` (the loader of the band LU's and the tangent scatter's kernels): a load that
    fails says False with one warning naming the kernels and the fallback, and is not retried until `reset`; a
    failing self-test counts as a failed load."""
    import logging

    from rhjax.linalg.native import NativeTargets

    calls = []

    def no_numba():
        calls.append(1)
        raise ImportError("no numba here")

    targets = NativeTargets("test kernels", "the portable path serves", no_numba, lambda: None,
                            logging.getLogger("rhjax.test_native"))
    with caplog.at_level("WARNING", logger="rhjax.test_native"):
        assert targets.available() is False
        assert targets.available() is False
    assert len(calls) == 1
    assert caplog.text.count("test kernels is unavailable") == 1 and "the portable path serves" in caplog.text
    targets.reset()
    assert targets.available() is False and len(calls) == 2

    def bad_self_test():
        raise RuntimeError("wrong numbers")

    failing = NativeTargets("checked kernels", "fallback", lambda: {}, bad_self_test, logging.getLogger("rhjax.test_native"))
    with caplog.at_level("WARNING", logger="rhjax.test_native"):
        assert failing.available() is False
    assert "checked kernels is unavailable (RuntimeError: wrong numbers)" in caplog.text
