"""Fixed-pattern sparse matrices: element scatter into CSR, host factorisation, one differentiable solve.

The pattern of a finite-element tangent never changes, so it is built once on the host (`np.unique` of
the element (row, col) keys) together with an *entry map*: for every element-matrix entry the position
of its CSR slot (or a dump slot `nnz` for entries on fixed dofs). Assembly is then one
`jax.ops.segment_sum` (jax-notes §2: 53 ms for 3.2M entries; `BCOO.sum_duplicates` is ~50× slower).

Factorisation is scipy's SuperLU (`splu`) with a symmetric ordering (`MMD_AT_PLUS_A`, `SymmetricMode`),
pip-only. The CSR arrays of `A` are handed to SuperLU as the CSC arrays of `Aᵀ` (no conversion) and
solved with `trans="T"`.

**The one callback.** `solve` is the only way from JAX to SuperLU: a `pure_callback` with
`vmap_method="expand_dims"`, so both the matrix and the right-hand side may carry batch axes. The host
routine factorises every *distinct* matrix once and solves all right-hand sides that share it with that one
factorisation (an unbatched matrix under a batched right-hand side, e.g. every row of a `jacrev`, costs one
factorisation); systems switched off by `where` are not factorised at all (a Newton batch whose member has
converged stops paying). `sparse_solve` is the same solve with a `custom_vjp` (one transposed solve).
"""

from __future__ import annotations

import dataclasses
import hashlib
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["CSRPattern", "Factorization", "assemble", "build_pattern", "factorize", "solve", "sparse_solve",
           "to_scipy"]


@dataclasses.dataclass(frozen=True, eq=False)
class CSRPattern:
    """Static CSR pattern of an `n × n` matrix assembled from element blocks.

    - `indptr (n+1,)`, `indices (nnz,)`: the CSR structure (sorted columns).
    - `entry_map (M,)`: CSR position of each flattened element entry, `nnz` for dropped ones.
    - `rows (nnz,)`: row of every stored entry (for transposes and VJPs).
    - `symmetric`: the pattern (not necessarily the values) is symmetric.

    Equal and hashed by content (a digest of `n`, `indptr`, `indices`, taken once): a pattern is a static
    argument of compiled programs, so two builds of the same mesh share them.
    """

    n: int
    indptr: np.ndarray
    indices: np.ndarray
    entry_map: np.ndarray
    rows: np.ndarray
    symmetric: bool
    digest: bytes = dataclasses.field(default=b"", repr=False)

    def __post_init__(self):
        if not self.digest:
            h = hashlib.sha1(np.int64(self.n).tobytes())
            h.update(np.ascontiguousarray(self.indptr, np.int64).tobytes())
            h.update(np.ascontiguousarray(self.indices, np.int64).tobytes())
            object.__setattr__(self, "digest", h.digest())

    def __hash__(self):
        return hash(self.digest)

    def __eq__(self, other):
        return isinstance(other, CSRPattern) and self.digest == other.digest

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


def assemble(values: jnp.ndarray, entry_map: jnp.ndarray, nnz: int) -> jnp.ndarray:
    """CSR data `(nnz,)` from flattened element entries `values (M,)` and their CSR slots `entry_map (M,)`.

    The entry map is an argument (not read from the pattern) so that it can be passed into a compiled
    program as data instead of being baked in as a constant (`CSRPattern.entry_map` is its host copy).
    """
    out = jax.ops.segment_sum(values.ravel(), entry_map, num_segments=nnz + 1)
    return out[:nnz]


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


def _host_solve(pattern, transpose, data, b, where, symmetric):
    """Solve every (matrix, right-hand side) pair of the broadcast leading axes; one factorisation per
    distinct matrix, none for pairs with `where` False (their solution is 0). A singular matrix gives NaN."""
    data, b, where = np.asarray(data, float), np.asarray(b, float), np.asarray(where, bool)
    lead = np.broadcast_shapes(data.shape[:-1], b.shape[:-1], where.shape)
    mats = data.reshape(-1, data.shape[-1])
    which = np.broadcast_to(np.arange(mats.shape[0]).reshape(data.shape[:-1]), lead).ravel()
    rhs = np.broadcast_to(b, lead + b.shape[-1:]).reshape(-1, b.shape[-1])
    active = np.broadcast_to(where, lead).ravel()
    sym = np.broadcast_to(np.asarray(symmetric, bool), lead).ravel()
    out = np.zeros_like(rhs)
    for m in np.unique(which[active]):
        members = np.flatnonzero((which == m) & active)
        try:
            lu = Factorization(mats[m], pattern, symmetric_values=bool(sym[members[0]]))
        except RuntimeError:  # singular: NaN, which the Newton turns into a failure flag
            out[members] = np.nan
            continue
        for i in members:
            out[i] = lu.solve(rhs[i], transpose=transpose)
    return out.reshape(lead + b.shape[-1:])


def solve(pattern: CSRPattern, data, b, *, transpose: bool = False, symmetric=False, where=True):
    """Solve `A x = b` (or `Aᵀ x = b`) for the CSR matrix `A = (data, pattern)` inside `jit` (not differentiable).

    **Main arguments:** `pattern` (static), `data (..., nnz)`, `b (..., n)`; under `vmap` either may be batched.

    **Other arguments:**

    - `transpose`: solve with `Aᵀ` (static).
    - `symmetric`: bool, may be traced: the values are symmetric (pivot on the diagonal only; module
      docstring of `Factorization`).
    - `where`: bool (broadcast against the leading axes): systems with False are skipped and return 0.
    """
    shape = jax.ShapeDtypeStruct(b.shape, b.dtype)
    return jax.pure_callback(partial(_host_solve, pattern, bool(transpose)), shape, data, b,
                             jnp.asarray(where, bool), jnp.asarray(symmetric, bool), vmap_method="expand_dims")


@partial(jax.custom_vjp, nondiff_argnums=(0, 1, 2))
def _sparse_solve(pattern, transpose, symmetric, data, b):
    return solve(pattern, data, b, transpose=transpose, symmetric=symmetric)


def _solve_fwd(pattern, transpose, symmetric, data, b):
    x = solve(pattern, data, b, transpose=transpose, symmetric=symmetric)
    return x, (data, x)


def _solve_bwd(pattern, transpose, symmetric, res, xbar):
    data, x = res
    bbar = solve(pattern, data, xbar, transpose=not transpose, symmetric=symmetric)
    rows, cols = jnp.asarray(pattern.rows), jnp.asarray(pattern.indices)
    # A x = b: Ā = −b̄ xᵀ; Aᵀ x = b: Ā = −x b̄ᵀ (on the stored entries only).
    left, right = (x, bbar) if transpose else (bbar, x)
    dbar = -jnp.take(left, rows, axis=-1) * jnp.take(right, cols, axis=-1)
    if dbar.ndim > data.ndim:  # several right-hand sides share one matrix
        dbar = dbar.reshape(-1, dbar.shape[-1]).sum(axis=0)
    return dbar, bbar


_sparse_solve.defvjp(_solve_fwd, _solve_bwd)


def sparse_solve(pattern: CSRPattern, data, b, *, transpose: bool = False, symmetric: bool = False):
    """`solve` with a reverse-mode rule: `b̄ = A⁻ᵀ x̄` (one transposed solve, one factorisation for all
    right-hand sides) and `Ā_ij = −b̄_i x_j` on the stored entries. `b (k, n)` solves k right-hand sides."""
    return _sparse_solve(pattern, bool(transpose), bool(symmetric), data, b)
