"""LAPACK's band LU as two pure, stateless operations inside a compiled program: `band_factor`, `band_solve`.

A narrow-band system (the ROP's `I/(hγ) − J` on a cell after a reverse Cuthill–McKee ordering: half-bandwidth
23 of 572 unknowns at 286 compartments) is cheapest in LAPACK's `gbtrf` / `gbtrs`: no symbolic phase, no
indirection, one Fortran call each. This module reaches them from a program without Python at run time:

- **Layout** (`BandLayout`, host, once per pattern): the RCM ordering, the bandwidths `kl`, `ku`, and where
  each (row, column) entry lives in LAPACK's packed array `ab (ldab, n)` (Fortran order; here the C-ordered
  `(n, ldab)` array, the same memory), `ldab = 2 kl + ku + 1` (the `kl` extra rows take the pivoting's fill).
- **Factor** `band_factor(ab, layout) -> (lu, piv)` and **solve** `band_solve(lu, piv, b, layout) -> x`: the
  factors are ordinary arrays that the program carries (a Rosenbrock step factorises once and its six stages
  solve with the same arrays), not state kept on the host. On a CPU each is an XLA custom call whose target is
  a native function (a numba `cfunc` calling scipy's `cython_lapack` directly), so a call costs the LAPACK
  routine plus about a microsecond, takes no GIL (two threads of programs run side by side) and is kept by
  JAX's persistent compile cache (the target is a name). Elsewhere, or without numba, the same routines through
  `jax.pure_callback` (scipy's wrappers: correct everywhere, with Python's cost per call). Batch axes (`vmap`)
  are leading axes, factorised and solved member by member in the same call.

A zero pivot (an exactly singular matrix) makes that member's factors NaN, so its solves are NaN (the caller's
failure flag), never an exception inside the program. Not differentiable (like every host solve here).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging

import jax
import jax.numpy as jnp
import numpy as np

from .native import NativeTargets

__all__ = ["BandLayout", "band_factor", "band_solve", "native_available"]

_log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, eq=False)
class BandLayout:
    """The band form of a sparse pattern: `perm` (new position → old unknown), `kl`, `ku` (lower and upper
    half-bandwidths in that ordering), `n`. Build with `BandLayout.from_pattern(rows, cols, n)`; `places(rows,
    cols)` gives each entry's place in the flat C-ordered `(n, ldab)` packed array. Equal layouts are equal and
    hash alike (a static field of a jitted module: a new mesh object of the same pattern compiles nothing)."""

    perm: np.ndarray
    kl: int
    ku: int

    def _key(self):
        return (self.kl, self.ku, hashlib.blake2b(np.ascontiguousarray(self.perm).tobytes(), digest_size=16).digest())

    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return isinstance(other, BandLayout) and (self is other or self._key() == other._key())

    @classmethod
    def from_pattern(cls, rows, cols, n: int) -> "BandLayout":
        """Reverse Cuthill–McKee on the symmetrised pattern of the (row, column) entries of an `(n, n)` matrix."""
        import scipy.sparse as sp  # noqa: PLC0415
        from scipy.sparse.csgraph import reverse_cuthill_mckee  # noqa: PLC0415

        rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
        A = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
        perm = np.asarray(reverse_cuthill_mckee((A + A.T).tocsr(), symmetric_mode=True), np.int64)
        rank = np.empty(n, np.int64)
        rank[perm] = np.arange(n)
        i, j = rank[rows], rank[cols]
        return cls(perm, int(np.max(i - j, initial=0)), int(np.max(j - i, initial=0)))

    @property
    def n(self) -> int:
        return int(self.perm.size)

    @property
    def ldab(self) -> int:
        return 2 * self.kl + self.ku + 1

    @property
    def rank(self) -> np.ndarray:
        """Old unknown → new position (the inverse of `perm`)."""
        rank = np.empty(self.n, np.int64)
        rank[self.perm] = np.arange(self.n)
        return rank

    @property
    def flops(self) -> float:
        """`n·kl·(kl + ku)`: the cost of one factorisation in this ordering."""
        return float(self.n) * self.kl * (self.kl + self.ku)

    def places(self, rows, cols) -> np.ndarray:
        """Flat places of entries `(rows, cols)` (old numbering) in the C-ordered `(n, ldab)` packed array:
        `A[i, j]` (new numbering) is `ab[kl + ku + i − j, j]` in LAPACK's Fortran `(ldab, n)` storage."""
        rank = self.rank
        i, j = rank[np.asarray(rows, np.int64)], rank[np.asarray(cols, np.int64)]
        if np.any(i - j > self.kl) or np.any(j - i > self.ku):
            raise ValueError("an entry lies outside the band of this layout")
        return j * self.ldab + (self.kl + self.ku + i - j)


# ---------------------------------------------------------------------------------------------------------------
# The host routines (numpy + scipy's wrappers): the fallback, and the reference the native ones are tested against.

def host_band_factor(ab, kl: int, ku: int, overwrite: bool = False):
    """LAPACK's `gbtrf` on one packed band matrix `ab (n, ldab)` (C-ordered: LAPACK's Fortran `(ldab, n)`, the
    same memory) through scipy's wrapper: `(lu (n, ldab), piv (n,), info)`, pivots 0-based as scipy gives them
    (the native path keeps LAPACK's 1-based ones); `info > 0` is an exactly zero pivot. `overwrite`: factorise
    in `ab`'s memory (a buffer the caller owns)."""
    from scipy.linalg.lapack import dgbtrf  # noqa: PLC0415

    lu, piv, info = dgbtrf(np.asarray(ab, np.float64).T, kl, ku, overwrite_ab=int(overwrite))
    return lu.T, piv, int(info)


def host_band_solve(lu, piv, b, kl: int, ku: int, trans: int = 0, overwrite: bool = False):
    """LAPACK's `gbtrs` with one matrix's factors from `host_band_factor` (0-based pivots): `b (n,)` or `(n, k)`;
    `trans=1` solves with the transpose; `overwrite`: solve in `b`'s memory (a copy the caller owns)."""
    from scipy.linalg.lapack import dgbtrs  # noqa: PLC0415

    return dgbtrs(np.asarray(lu, np.float64).T, kl, ku, b, piv, trans=trans, overwrite_b=int(overwrite))[0]


def _factor_host(ab, kl, ku):
    ab = np.asarray(ab, np.float64)
    lead, (n, ldab) = ab.shape[:-2], ab.shape[-2:]
    lu = np.empty(ab.shape, np.float64)
    piv = np.empty(lead + (n,), np.int32)
    for k in np.ndindex(*lead):
        f, p, info = host_band_factor(ab[k], kl, ku)
        lu[k] = np.nan if info > 0 else f
        piv[k] = p + 1  # the native path's convention: LAPACK's 1-based pivots
    return lu, piv


def _solve_host(lu, piv, b, kl, ku):
    lu, piv, b = np.asarray(lu, np.float64), np.asarray(piv), np.asarray(b, np.float64)
    x = np.empty(b.shape, np.float64)
    for k in np.ndindex(*b.shape[:-1]):
        x[k] = host_band_solve(lu[k], piv[k] - 1, b[k], kl, ku)
    return x


# ---------------------------------------------------------------------------------------------------------------
# The native custom calls (`_band_kernels`): their `dims` input (int32) is (n, kl, ku, ldab, batch).

_FACTOR, _SOLVE = "rhjax_band_factor", "rhjax_band_solve"


def _load_kernels() -> dict:
    from . import _band_kernels as kernels  # noqa: PLC0415  (numba: imported and loaded only here)

    return {_FACTOR: kernels.factor, _SOLVE: kernels.solve}


def _self_test():
    """A tridiagonal system that needs pivoting, factorised and solved by the native calls, against numpy."""
    n = 5
    A = np.diag(np.full(n, 0.5)) + np.diag(np.full(n - 1, 2.0), 1) + np.diag(np.full(n - 1, 1.0), -1)
    rows, cols = np.nonzero(A)
    layout = BandLayout(np.arange(n), 1, 1)
    ab = np.zeros(n * layout.ldab)
    ab[layout.places(rows, cols)] = A[rows, cols]
    b = np.arange(1.0, n + 1)

    @jax.jit
    def run(ab, b):
        lu, piv = _factor_call(layout, ab, native=True)
        return _solve_call(layout, lu, piv, b, native=True)

    x = np.asarray(run(ab.reshape(n, layout.ldab), b))  # eagerly, on the CPU (`NativeTargets`)
    if not np.allclose(x, np.linalg.solve(A, b), rtol=1e-12, atol=1e-12):
        raise RuntimeError(f"native band LU self-test: {x} against {np.linalg.solve(A, b)}")


# compiled (numba, cached on disk), registered and proven by a small factor + solve against numpy, once per process
_TARGETS = NativeTargets("native band LU", "band solves go through jax.pure_callback", _load_kernels,
                         lambda: _self_test(), _log)
_native = _TARGETS.available  # the native targets are registered and proven
_reset_native = _TARGETS.reset  # forget the outcome (tests)


def native_available() -> bool:
    """The native custom calls are registered (numba importable and a CPU-capable jaxlib)."""
    return _native()


def _dims(layout: BandLayout, batch: int) -> jax.Array:
    return jnp.asarray(np.array([layout.n, layout.kl, layout.ku, layout.ldab, batch], np.int32))


def _lead_size(shape) -> int:
    return int(np.prod(shape, dtype=np.int64))


def _factor_call(layout: BandLayout, ab, native=None):
    lead = ab.shape[:-2]
    shapes = (jax.ShapeDtypeStruct(ab.shape, jnp.float64), jax.ShapeDtypeStruct(lead + (layout.n,), jnp.int32))

    def custom_call(a):
        return jax.ffi.ffi_call(_FACTOR, shapes, custom_call_api_version=3, legacy_backend_config="",
                                has_side_effect=False)(a, _dims(layout, _lead_size(lead)))

    def callback(a):
        return jax.pure_callback(lambda a: _factor_host(a, layout.kl, layout.ku), shapes, a,
                                 vmap_method="broadcast_all")

    if native is None:
        native = _native()
    if not native:
        return callback(ab)
    return jax.lax.platform_dependent(ab, cpu=custom_call, default=callback)


def _solve_call(layout: BandLayout, lu, piv, b, native=None):
    lead = b.shape[:-1]
    shape = jax.ShapeDtypeStruct(b.shape, jnp.float64)

    def custom_call(lu, piv, b):
        return jax.ffi.ffi_call(_SOLVE, shape, custom_call_api_version=3, legacy_backend_config="",
                                has_side_effect=False)(lu, piv, b, _dims(layout, _lead_size(lead)))

    def callback(lu, piv, b):
        return jax.pure_callback(lambda *a: _solve_host(*a, layout.kl, layout.ku), shape, lu, piv, b,
                                 vmap_method="broadcast_all")

    if native is None:
        native = _native()
    if not native:
        return callback(lu, piv, b)
    return jax.lax.platform_dependent(lu, piv, b, cpu=custom_call, default=callback)


def _broadcast(axis_size, args, in_batched):
    return [a if batched else jnp.broadcast_to(a, (axis_size,) + a.shape) for a, batched in zip(args, in_batched)]


def _check_shape(name: str, x, tail: tuple) -> None:
    # the native calls trust the layout's sizes: a wrong shape would be read (and written) out of bounds
    if x.ndim < len(tail) or tuple(x.shape[-len(tail):]) != tail:
        raise ValueError(f"parameter '{name}': its last axes must be {tail} for this BandLayout, got shape "
                         f"{tuple(x.shape)}")


def band_factor(ab, layout: BandLayout):
    """LU factors `(lu, piv)` of the packed band matrices `ab (..., n, ldab)` (`layout`'s C-ordered packing;
    the `kl` rows above the band are zero on input). Leading axes (and `vmap`) are a batch."""
    ab = jnp.asarray(ab, jnp.float64)
    _check_shape("ab", ab, (layout.n, layout.ldab))

    @jax.custom_batching.custom_vmap
    def call(ab):
        return _factor_call(layout, ab)

    @call.def_vmap
    def _batched(axis_size, in_batched, ab):
        return call(ab), (True, True)

    return call(ab)


def band_solve(lu, piv, b, layout: BandLayout):
    """`x` with `A x = b` for the factors of `band_factor`; `b (..., n)` in the layout's ordering. Leading axes
    (and `vmap`) are a batch, broadcast between the factors and `b` (one factorisation serves many right-hand
    sides, or one right-hand side many factorisations)."""
    lu, piv, b = jnp.asarray(lu, jnp.float64), jnp.asarray(piv, jnp.int32), jnp.asarray(b, jnp.float64)
    _check_shape("lu", lu, (layout.n, layout.ldab))
    _check_shape("piv", piv, (layout.n,))
    _check_shape("b", b, (layout.n,))
    lead = jnp.broadcast_shapes(lu.shape[:-2], piv.shape[:-1], b.shape[:-1])
    lu, piv = jnp.broadcast_to(lu, lead + lu.shape[-2:]), jnp.broadcast_to(piv, lead + piv.shape[-1:])
    b = jnp.broadcast_to(b, lead + b.shape[-1:])

    @jax.custom_batching.custom_vmap
    def call(lu, piv, b):
        return _solve_call(layout, lu, piv, b)

    @call.def_vmap
    def _batched(axis_size, in_batched, lu, piv, b):
        return call(*_broadcast(axis_size, (lu, piv, b), in_batched)), True

    return call(lu, piv, b)
