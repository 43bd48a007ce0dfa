"""A linearly implicit, L-stable Rosenbrock method (Rodas4) as a diffrax solver.

The ROP system is stiff twice over: diffusion (`D2 λ_max(−Δ)` ≈ 45/s caps RK4 at dt ≈ 0.06 s) and the
reaction itself (local 2×2 blocks reach −12/s in the patch, which caps an exponential integrator with an
explicit reaction, `rhjax.rop.etdrk4`), while the pattern forms over thousands of seconds. A Rosenbrock
method treats the whole Jacobian implicitly but solves only *linear* systems: with `J = ∂f/∂y` at the step
start and `G = I/(hγ) − J`, each stage is

    G K_i = f(t₀ + α_i h, y₀ + Σ_{j<i} a_ij K_j) + Σ_{j<i} (c_ij / h) K_j + h γ_i ∂f/∂t,
    y₁ = y₀ + Σ m_i K_i,          error = Σ e_i K_i,

(the transformed form of Hairer & Wanner, *Solving ODEs II*, §IV.7), so one factorisation of `G` serves
all six stages of a step. The coefficients are those of RODAS4 (Hairer & Wanner 1996, §VI.4, γ = 1/4): order
4 with an embedded order-3 solution, L-stable and stiffly accurate, so a large step damps every fast mode
instead of oscillating, and near an equilibrium the step grows without bound (`h → ∞` is a Newton step).

The Jacobian must be exact (a Rosenbrock method is not a W-method: a stale `J` costs order and stability).
`Rodas4(jacobian=...)` takes a function `(t, y, args) -> (n, n)` of the raveled state (`jax.flatten_util`
order); without one it is `jax.jacfwd` of the vector field. `linear_solver` factors `G` (`DenseLU`: LAPACK
`getrf` through `rhjax.linalg.dense.lu_factor`; `BandedLU`: block-tridiagonal elimination after a bandwidth-reducing
ordering, for the sparse Jacobians of mesh problems; `HostBandLU`: LAPACK's band LU on the same kind of
ordering, called natively from the program with its factors as arrays, for small meshes; `SparseLU`: a sparse
direct solver on the host for large ones; all vmappable).
"""

from __future__ import annotations

from typing import Callable, ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ..linalg.dense import lu_factor, lu_solve
from .rk4 import AdaptiveOneStep

__all__ = ["BandedLU", "DenseLU", "HostBandLU", "Rodas4", "SparseLU"]


class DenseLU(eqx.Module):
    """Dense LU with partial pivoting (`rhjax.linalg.dense.lu_factor` / `lu_solve`: JAX's, under `vmap` in
    chunks that jaxlib never splits over its thread pool, so batches in threads cannot hang in its LAPACK)."""

    def factor(self, G):
        return lu_factor(G)

    def factor_shifted(self, J, shift):
        """Factors of `shift·I − J` for a dense `J`."""
        return lu_factor(shift * jnp.eye(J.shape[0], dtype=J.dtype) - J)

    def solve(self, factors, b):
        return lu_solve(factors, b)

    @property
    def name(self) -> str:
        """What factorises, as result files record it (`RopSolution.linear_solver`)."""
        return "dense"


class BandedLU(eqx.Module):
    """LU of a sparse matrix with a fixed pattern as a block-tridiagonal matrix (no fill outside the band).

    Build with `BandedLU.from_pattern(rows, cols, n)`: a reverse Cuthill–McKee ordering of the pattern (host,
    scipy, once per mesh) gives half-bandwidth β, and the permuted matrix, cut into `⌈n/β⌉` blocks of size β
    (padded with the identity), is block tridiagonal. `factor` is block Gaussian elimination (a `lax.scan`;
    partial pivoting inside each diagonal block, none between blocks, so meant for matrices like
    `I/(hγ) − J` whose diagonal blocks dominate), `O(n β²)` flops instead of `O(n³)`: at N = 286 compartments
    (572 unknowns, β = 25) ≈ 1e6 flops against 1.2e8 for `DenseLU`. Vmappable.

    `perm` `(n,)`: the ordering; `block`, `blocks`: β and the block count (static).
    """

    perm: jax.Array
    slot: jax.Array  # per pattern entry: its place in the flat (D, L, U) block storage
    diag_slot: jax.Array  # per padded unknown: its diagonal place in D
    block: int = eqx.field(static=True)
    blocks: int = eqx.field(static=True)

    @classmethod
    def from_pattern(cls, rows, cols, n: int, min_block: int = 0) -> "BandedLU":
        """From the (row, column) positions of every possibly nonzero entry of the `(n, n)` matrix; blocks of
        `max(β, min_block)` (fewer, larger blocks: fewer sequential steps of the elimination)."""
        import scipy.sparse
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        rows, cols = np.asarray(rows), np.asarray(cols)
        pattern = scipy.sparse.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
        pattern = (pattern + pattern.T + scipy.sparse.eye(n)).tocsr()
        perm = np.asarray(reverse_cuthill_mckee(pattern, symmetric_mode=True))
        rank = np.empty(n, dtype=int)
        rank[perm] = np.arange(n)
        m = max(int(np.abs(rank[rows] - rank[cols]).max(initial=0)), 1, min_block)
        nb = -(-n // m)
        pr, pc = rank[rows], rank[cols]
        kr, kc, a, b = pr // m, pc // m, pr % m, pc % m
        # flat storage: D_k (nb blocks), then L_k (block row k + 1, column k; nb − 1), then U_k (row k, column k + 1)
        block_index = np.where(kr == kc, kr, np.where(kr == kc + 1, nb + kr - 1, 2 * nb - 1 + kr))
        slot = block_index * m * m + a * m + b
        idx = np.arange(nb * m)
        diag_slot = (idx // m) * m * m + (idx % m) * (m + 1)
        return cls(jnp.asarray(perm), jnp.asarray(slot), jnp.asarray(diag_slot), m, nb)

    def factor_shifted(self, J, shift):
        """Factors of `shift·I − J`: `J` dense `(n, n)`, or the values `(nnz,)` of the pattern entries given to
        `from_pattern` (in that order; repeated entries add), which builds the band blocks without a dense matrix."""
        if J.ndim == 2:
            return self.factor(shift * jnp.eye(J.shape[0], dtype=J.dtype) - J)
        m, nb, n = self.block, self.blocks, self.perm.shape[0]
        flat = jnp.zeros((3 * nb - 2) * m * m, dtype=J.dtype).at[self.slot].add(-J)
        flat = flat.at[self.diag_slot].add(jnp.where(jnp.arange(nb * m) < n, shift, 1.0))
        D = flat[: nb * m * m].reshape(nb, m, m)
        L = flat[nb * m * m: (2 * nb - 1) * m * m].reshape(nb - 1, m, m)
        U = flat[(2 * nb - 1) * m * m:].reshape(nb - 1, m, m)
        return self._eliminate(D, L, U)

    def _padded(self, G):
        m, nb, n = self.block, self.blocks, G.shape[0]
        Gp = jnp.eye(m * nb, dtype=G.dtype).at[:n, :n].set(G[self.perm][:, self.perm])
        return Gp.reshape(nb, m, nb, m)

    def factor(self, G):
        """Factors of a dense `(n, n)` matrix with (at most) the pattern of `from_pattern`."""
        Gb = self._padded(G)
        k = np.arange(self.blocks)
        return self._eliminate(Gb[k, :, k, :], Gb[k[1:], :, k[:-1], :], Gb[k[:-1], :, k[1:], :])

    def _eliminate(self, D, L, U):

        def eliminate(S_prev, lu):  # S_k = D_k − L_k S_{k−1}⁻¹ U_{k−1}
            d, low, up = lu
            fac = lu_factor(S_prev)
            X = lu_solve(fac, up)
            return d - low @ X, (fac, X)

        S_last, (facs, X) = jax.lax.scan(eliminate, D[0], (D[1:], L, U))
        last = lu_factor(S_last)
        facs = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), facs, last)
        return facs, X, L

    @property
    def name(self) -> str:
        """What factorises, as result files record it (`RopSolution.linear_solver`)."""
        return "band-elimination"

    def solve(self, factors, b):
        (lus, pivs), X, L = factors
        m, nb, n = self.block, self.blocks, b.shape[0]
        bp = jnp.zeros(m * nb, dtype=b.dtype).at[:n].set(b[self.perm]).reshape(nb, m)

        def forward(z_prev, inp):  # z_k = S_k⁻¹ (b_k − L_k z_{k−1})
            lu, piv, low, bk = inp
            z = lu_solve((lu, piv), bk - low @ z_prev)
            return z, z

        z0 = lu_solve((lus[0], pivs[0]), bp[0])
        _, z = jax.lax.scan(forward, z0, (lus[1:], pivs[1:], L, bp[1:]))
        z = jnp.concatenate([z0[None], z])

        def backward(x_next, inp):  # x_k = z_k − X_k x_{k+1}
            zk, Xk = inp
            x = zk - Xk @ x_next
            return x, x

        _, x = jax.lax.scan(backward, z[-1], (z[:-1], X), reverse=True)
        xp = jnp.concatenate([x, z[-1:]]).reshape(-1)[:n]
        return jnp.zeros_like(b).at[self.perm].set(xp)


class SparseLU(eqx.Module):
    """A direct LU on the host (`rhjax.linalg.sparse.solve`: MKL PARDISO where installed, else SuperLU; or
    LAPACK's band LU after an RCM ordering, `solver="banded"`).

    Build with `SparseLU.from_pattern(rows, cols, n)` (the CSR pattern, once per mesh). `factor_shifted`
    only assembles the CSR values of `shift·I − J` inside the program; the host factorises them at the first
    `solve` and keeps the factors (`linalg.sparse.POOL`, keyed by the values), so the six stages of a
    Rodas4 step share one factorisation. A nested-dissection ordering has fill `O(n log n)` on a 2-D mesh,
    against `O(n^1.5)` for the band of `BandedLU`, and no sequential scan of `⌈n/β⌉` block steps: PARDISO once
    the band is wide (`rhjax.rop.solve.BAND_FLOPS_MAX`, benchmarks/README.md §1c); below that `HostBandLU` (the
    same band LU as `solver="banded"` here, without the pool's Python). Not differentiable (a host solve);
    vmappable (the host factorises the batch's distinct matrices in parallel threads).

    `pattern`: the `CSRPattern` (static); `slot` `(nnz_J,)`: CSR place of each entry of `J`'s pattern;
    `diag_slot` `(n,)`: CSR place of each diagonal; `solver`: `"auto"`, `"pardiso"`, `"superlu"` or `"banded"`
    (static).
    """

    slot: jax.Array
    diag_slot: jax.Array
    pattern: "CSRPattern" = eqx.field(static=True)  # noqa: F821  (rhjax.linalg.sparse, imported when used)
    solver: str = eqx.field(static=True, default="auto")

    @classmethod
    def from_pattern(cls, rows, cols, n: int, solver: str = "auto") -> "SparseLU":
        """From the (row, column) positions of every possibly nonzero entry of the `(n, n)` matrix (the order of
        the values `factor_shifted` takes; repeated entries add)."""
        from ..linalg import sparse as _sparse  # noqa: PLC0415  (loaded when a host LU is asked for)

        rows, cols, k = np.asarray(rows), np.asarray(cols), np.arange(n)
        pattern = _sparse.build_pattern(np.concatenate([rows, k]), np.concatenate([cols, k]), n)
        slot, diag = pattern.entry_map[: rows.size], pattern.entry_map[rows.size:]
        return cls(jnp.asarray(slot), jnp.asarray(diag), pattern, _sparse.resolve_solver(solver))

    def factor_shifted(self, J, shift):
        """CSR values of `shift·I − J`: `J` the `(nnz_J,)` values of the pattern entries (or dense `(n, n)`)."""
        if J.ndim == 2:
            p = self.pattern
            return (shift * jnp.eye(p.n, dtype=J.dtype) - J)[jnp.asarray(p.rows), jnp.asarray(p.indices)]
        data = jnp.zeros(self.pattern.nnz, dtype=J.dtype).at[self.slot].add(-J)
        return data.at[self.diag_slot].add(shift)

    @property
    def name(self) -> str:
        """What factorises, as result files record it (`RopSolution.linear_solver`): the resolved host solver,
        `"pardiso"`, `"superlu"` or `"lapack-band"`."""
        return "lapack-band" if self.solver == "banded" else self.solver

    def solve(self, factors, b):
        from ..linalg import sparse as _sparse  # noqa: PLC0415

        return _sparse.solve(self.pattern, factors, b, solver=self.solver)


class HostBandLU(eqx.Module):
    """LAPACK's band LU (`gbtrf` / `gbtrs`) after a reverse Cuthill–McKee ordering, called from the program
    (`rhjax.linalg.band`: a native custom call on a CPU, no Python at run time; a `pure_callback` elsewhere).

    Build with `HostBandLU.from_pattern(rows, cols, n)` (once per mesh). `factor_shifted` scatters `shift·I − J`
    into LAPACK's packed band inside the program and factorises it; the factors are arrays that the step carries
    to its six stage solves, so nothing is kept on the host between calls. For the narrow bands of small cells
    the cheapest factorisation here (fig2a, 286 compartments: β = 23, about 0.1 ms; benchmarks/README.md §1c).
    Not differentiable; vmappable (a batch is factorised member by member in one call).

    `place` `(nnz_J,)`, `diag_place` `(n,)`: where each entry of `J`'s pattern and each diagonal goes in the flat
    packed array; `perm`, `rank` `(n,)`: the ordering and its inverse; `rows`, `cols`: the pattern (a dense `J`
    is read there);
    `layout`: the `rhjax.linalg.band.BandLayout` (static).
    """

    place: jax.Array
    diag_place: jax.Array
    perm: jax.Array
    rank: jax.Array
    rows: jax.Array
    cols: jax.Array
    layout: "BandLayout" = eqx.field(static=True)  # noqa: F821  (rhjax.linalg.band, imported when used)

    @classmethod
    def from_pattern(cls, rows, cols, n: int, layout=None) -> "HostBandLU":
        """From the (row, column) positions of every possibly nonzero entry of the `(n, n)` matrix (the order of
        the values `factor_shifted` takes; repeated entries add); `layout`: its `BandLayout` with the diagonal,
        where the caller has made it already."""
        from ..linalg.band import BandLayout  # noqa: PLC0415

        rows, cols, k = np.asarray(rows), np.asarray(cols), np.arange(n)
        if layout is None:
            layout = BandLayout.from_pattern(np.concatenate([rows, k]), np.concatenate([cols, k]), n)
        return cls(jnp.asarray(layout.places(rows, cols)), jnp.asarray(layout.places(k, k)),
                   jnp.asarray(layout.perm), jnp.asarray(layout.rank), jnp.asarray(rows), jnp.asarray(cols), layout)

    def factor_shifted(self, J, shift):
        """Factors `(lu, piv)` of `shift·I − J`: `J` the `(nnz_J,)` values of the pattern entries (or dense)."""
        from ..linalg.band import band_factor  # noqa: PLC0415

        lay = self.layout
        ab = jnp.zeros(lay.n * lay.ldab, dtype=jnp.float64)
        if J.ndim == 2:  # read at each pattern entry (a repeated one is written twice with the same value)
            ab = ab.at[self.place].set(-J[self.rows, self.cols])
        else:
            ab = ab.at[self.place].add(-J)
        return band_factor(ab.at[self.diag_place].add(shift).reshape(lay.n, lay.ldab), lay)

    @property
    def name(self) -> str:
        """What factorises, as result files record it (`RopSolution.linear_solver`): `"lapack-band"` called
        natively, `"lapack-band-callback"` through `jax.pure_callback` (no numba, or not a CPU)."""
        from ..linalg.band import native_available  # noqa: PLC0415

        return "lapack-band" if native_available() and jax.default_backend() == "cpu" else "lapack-band-callback"

    def solve(self, factors, b):
        from ..linalg.band import band_solve  # noqa: PLC0415

        lu, piv = factors
        return band_solve(lu, piv, b[self.perm], self.layout)[self.rank].astype(b.dtype)


def _lower(rows):
    s = len(rows) + 1
    out = np.zeros((s, s))
    for i, r in enumerate(rows, start=1):
        out[i, : len(r)] = r
    return out


# RODAS4 (Hairer & Wanner 1996), transformed form of the module docstring.
_M = (1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950, 1.0, 1.0)
_A = _lower([(1.544,), (0.9466785280815826, 0.2557011698983284),
             (3.314825187068521, 2.896124015972201, 0.9986419139977817), _M[:4], _M[:5]])
_C = _lower([(-5.6688,), (-2.430093356833875, -0.2063599157091915),
             (-0.1073529058151375, -9.594562251023355, -20.47028614809616),
             (7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160),
             (8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136, -6.058818238834054)])
_ALPHA = (0.0, 0.386, 0.21, 0.63, 1.0, 1.0)
_GAMMA_I = (0.25, -0.1043, 0.1035, -0.0362, 0.0, 0.0)
_E = (0.0, 0.0, 0.0, 0.0, 0.0, 1.0)  # y₁ minus the embedded order-3 solution: the last stage itself


class Rodas4(AdaptiveOneStep):
    """RODAS4 (module docstring) for `diffeqsolve`, with any step-size controller (error order 3).

    **Arguments:**

    - `jacobian`: `(t, y, args) -> J`, the exact Jacobian of the vector field with respect to the raveled state
      (`jax.flatten_util.ravel_pytree(y)` order): dense `(n, n)`, or with a `BandedLU`, `HostBandLU` or
      `SparseLU` the `(nnz,)` values of its pattern; pass an `eqx.Module` or a `jax.tree_util.Partial` so a new value of its
      data compiles nothing.
      `None`: `jax.jacfwd` of the vector field (dense).
    - `linear_solver`: factors `G = I/(hγ) − J` once per step (`factor_shifted(J, 1/(hγ))`,
      `solve(factors, b)`): `DenseLU()` (default), or for a sparse Jacobian `BandedLU.from_pattern(...)` (in the
      program, differentiable), `HostBandLU.from_pattern(...)` (LAPACK's band LU, native: narrow bands) or
      `SparseLU.from_pattern(...)` (host sparse direct: large meshes).
    """

    jacobian: Callable | None = None
    linear_solver: DenseLU | BandedLU | HostBandLU | SparseLU = DenseLU()
    gamma: ClassVar[float] = 0.25

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        h = t1 - t0
        z0, unravel = ravel_pytree(y0)

        def f(t, z):
            return ravel_pytree(terms.vf(t, unravel(z), args))[0]

        if self.jacobian is None:
            J = jax.jacfwd(lambda z: f(t0, z))(z0)
        else:
            J = self.jacobian(t0, y0, args)
        f_t = jax.jvp(lambda t: f(t, z0), (t0,), (jnp.ones_like(t0),))[1]  # zero (and folded away) if autonomous
        factors = self.linear_solver.factor_shifted(J, 1.0 / (h * self.gamma))
        K = []
        for i in range(len(_M)):
            zi = z0 + sum((_A[i, j] * K[j] for j in range(i) if _A[i, j] != 0.0), jnp.zeros_like(z0))
            rhs = f(t0 + _ALPHA[i] * h, zi) + sum((_C[i, j] / h * K[j] for j in range(i)), jnp.zeros_like(z0))
            if _GAMMA_I[i] != 0.0:
                rhs = rhs + h * _GAMMA_I[i] * f_t
            K.append(self.linear_solver.solve(factors, rhs))
        z1 = z0 + sum(m * k for m, k in zip(_M, K))
        err = sum(e * k for e, k in zip(_E, K) if e != 0.0)
        y1 = unravel(z1)
        return y1, unravel(err), dict(y0=y0, y1=y1), None, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)
