"""Fixed-pattern sparse matrices: element scatter into CSR, host factorisation, a differentiable solve.

The pattern of a finite-element tangent never changes, so it is built once on the host (`np.unique` of
the element (row, col) keys) together with an *entry map*: for every element-matrix entry the position
of its CSR slot (or a dump slot `nnz` for entries on fixed dofs). Assembly is then one
`jax.ops.segment_sum` (jax-notes §2: 53 ms for 3.2M entries; `BCOO.sum_duplicates` is ~50× slower).

Factorisation is scipy's SuperLU (`splu`) with a symmetric ordering (`MMD_AT_PLUS_A`, `SymmetricMode`),
pip-only. The CSR arrays of `A` are handed to SuperLU as the CSC arrays of `Aᵀ` (no conversion) and
solved with `trans="T"`.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["CSRPattern", "assemble", "build_pattern", "factorize", "sparse_solve", "to_scipy"]


@dataclasses.dataclass(frozen=True, eq=False)
class CSRPattern:
    """Static CSR pattern of an `n × n` matrix assembled from element blocks.

    - `indptr (n+1,)`, `indices (nnz,)`: the CSR structure (sorted columns).
    - `entry_map (M,)`: CSR position of each flattened element entry, `nnz` for dropped ones.
    - `rows (nnz,)`: row of every stored entry (for transposes and VJPs).
    - `symmetric`: the pattern (not necessarily the values) is symmetric.
    """

    n: int
    indptr: np.ndarray
    indices: np.ndarray
    entry_map: np.ndarray
    rows: np.ndarray
    symmetric: bool

    @property
    def nnz(self) -> int:
        return int(self.indices.shape[0])


def build_pattern(rows: np.ndarray, cols: np.ndarray, n: int) -> CSRPattern:
    """Pattern and entry map for element entries at global `(rows, cols)`; negative indices are dropped."""
    rows = np.asarray(rows, np.int64).ravel()
    cols = np.asarray(cols, np.int64).ravel()
    ok = (rows >= 0) & (cols >= 0)
    keys = rows[ok] * n + cols[ok]
    uniq, inv = np.unique(keys, return_inverse=True)
    r, c = uniq // n, uniq % n
    indptr = np.zeros(n + 1, np.int64)
    np.add.at(indptr, r + 1, 1)
    indptr = np.cumsum(indptr)
    entry_map = np.full(rows.shape[0], uniq.shape[0], np.int64)
    entry_map[ok] = inv
    tkeys = c * n + r
    symmetric = bool(np.array_equal(np.sort(tkeys), uniq))
    return CSRPattern(n=n, indptr=indptr, indices=c.astype(np.int32), entry_map=entry_map, rows=r, symmetric=symmetric)


def assemble(values: jnp.ndarray, pattern: CSRPattern) -> jnp.ndarray:
    """CSR data `(nnz,)` from flattened element entries `values (M,)` (same order as the entry map)."""
    out = jax.ops.segment_sum(values.ravel(), jnp.asarray(pattern.entry_map), num_segments=pattern.nnz + 1)
    return out[: pattern.nnz]


def to_scipy(data, pattern: CSRPattern) -> sp.csr_matrix:
    return sp.csr_matrix((np.asarray(data), pattern.indices, pattern.indptr), shape=(pattern.n, pattern.n))


class Factorization:
    """SuperLU factors of a CSR matrix; `solve(b)` solves `A x = b`, `solve(b, transpose=True)` `Aᵀ x = b`."""

    def __init__(self, data, pattern: CSRPattern, *, symmetric_values: bool = True):
        # CSR(A) == CSC(Aᵀ): factor Aᵀ without a format conversion, solve with trans="T".
        at = sp.csc_matrix((np.asarray(data, float), pattern.indices, pattern.indptr), shape=(pattern.n, pattern.n))
        self._lu = spla.splu(
            at,
            permc_spec="MMD_AT_PLUS_A",
            # The shell tangent is diagonally dominant near a stable equilibrium (also the slightly
            # unsymmetric follower one): pivoting on the diagonal keeps the symmetric ordering's fill.
            diag_pivot_thresh=0.0 if symmetric_values else 0.01,
            options={"SymmetricMode": True},
        )

    def solve(self, b, transpose: bool = False):
        return self._lu.solve(np.asarray(b, float), trans="N" if transpose else "T")


def factorize(data, pattern: CSRPattern, *, symmetric_values: bool = True) -> Factorization:
    """Host factorisation of the CSR matrix `(data, pattern)`."""
    return Factorization(data, pattern, symmetric_values=symmetric_values)


def _host_solve(pattern, transpose, data, b):
    f = Factorization(data, pattern, symmetric_values=False)
    b = np.asarray(b)
    if b.ndim == 1:
        return f.solve(b, transpose=transpose)
    # vmap_method="expand_dims": one factorisation, many right-hand sides (leading batch axes).
    flat = b.reshape(-1, b.shape[-1])
    return np.stack([f.solve(v, transpose=transpose) for v in flat]).reshape(b.shape)


def _callback_solve(pattern, transpose, data, b):
    shape = jax.ShapeDtypeStruct(b.shape, b.dtype)
    return jax.pure_callback(
        partial(_host_solve, pattern, transpose), shape, data, b, vmap_method="expand_dims"
    )


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def sparse_solve(pattern: CSRPattern, data: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Solve `A x = b` for the CSR matrix `A = (data, pattern)`, inside `jit`, differentiable in both.

    A `pure_callback` to SuperLU (host). Reverse mode: `b̄ = A⁻ᵀ x̄` (one transposed solve) and
    `Ā_ij = −b̄_i x_j` on the stored entries. `vmap` over `b` batches right-hand sides in one call.
    """
    return _callback_solve(pattern, False, data, b)


def _solve_fwd(pattern, data, b):
    x = _callback_solve(pattern, False, data, b)
    return x, (data, x)


def _solve_bwd(pattern, res, xbar):
    data, x = res
    bbar = _callback_solve(pattern, True, data, xbar)
    rows = jnp.asarray(pattern.rows)
    cols = jnp.asarray(pattern.indices)
    dbar = -jnp.take(bbar, rows, axis=-1) * jnp.take(x, cols, axis=-1)
    if dbar.ndim > 1:
        dbar = dbar.reshape(-1, dbar.shape[-1]).sum(axis=0)
    return dbar, bbar


sparse_solve.defvjp(_solve_fwd, _solve_bwd)
