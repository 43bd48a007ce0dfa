"""Auxin-driven ROP activation (paper Eqs 2–3) on a compartment mesh: parameters, vector field, Jacobian.

    dRa/dt = D1 ΔRa + a + Ri (k1 + k2 Ra² A) − c Ra − (r + p·[i on outline]) Ra
    dRi/dt = D2 ΔRi + b − e Ri − Ri (k1 + k2 Ra² A) + c Ra

Ra (active, membrane bound, slow D1) is the self-activating species, Ri (inactive, cytosolic, fast
D2) the substrate it depletes. The state is the tuple `(Ra, Ri)` of `(N,)` arrays. The right-hand side
is the sum of a linear diffusion part `(D1 ΔRa, D2 ΔRi)` and a local reaction part (`rop_reaction`):
compartment i's reaction depends on compartment i's state only.

**Initial condition** (`initial_state`): the interior uniform fixed point for the local auxin level
(`uniform_fixed_point(params, A)`, elementwise) multiplied by `1 + noise·ξ`, ξ standard normal
from `numpy.random.default_rng(seed)`, independently per compartment and species (noise = 1 %). A noise
large enough to make a concentration negative (`noise ≥ 1/max(−ξ)`, about 0.25 for 286 compartments) is refused.

**Jacobian**: `rop_jacobian` is `jax.jacfwd` of the vector field (dense 2N × 2N). `rop_lambda_max`
(the RK4 step bound) and `max_growth` (the linear stability of an equilibrium) both read it from
autodiff, so they cannot drift from the equations.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.sparse.linalg

from ..errors import ParameterError, StabilityError, check_array, check_choice
from ..mesh.cell import CellMesh
from ..spec import RATE_MAX, guard_params, param
from .transport import Laplacian, at_rows, laplacian, row_scaled

__all__ = ["RopJacobian", "RopParams", "RopSystem", "boundary_weights", "initial_state", "max_growth",
           "reaction_jacobian_blocks",
           "RopJacobianValues", "rop_jacobian", "rop_jacobian_pattern", "rop_lambda_max", "rop_reaction", "rop_system",
           "rop_vector_field", "uniform_fixed_point"]


class RopParams(eqx.Module):
    """Parameters of Eqs 2–3 (Table 1, identical for Figs 2A–D); every field a traced float64 array.

    `D1` 0.01 and `D2` 1.0 (length²/s): diffusion of active / inactive ROP; `a` 0 (conc/s): active
    production; `r` 0.01 (1/s): active degradation; `p` 0.01 (1/s): extra active degradation on
    compartments on the cell outline; `k1` 0.01 (1/s): constant activation; `k2` 0.015
    (1/(conc³ s)): auxin-dependent autoactivation; `c` 0.1 (1/s): inactivation; `b` 0.01 (conc/s):
    inactive production; `e` 0 (1/s): inactive degradation. Ranges: `rhjax.spec.specs(RopParams)`.
    """

    D1: jax.Array = param(0.01, "length^2/s", "active ROP diffusion rate", lo=0.0, hi=RATE_MAX)
    a: jax.Array = param(0.0, "conc/s", "active ROP production", lo=0.0, hi=RATE_MAX)
    # r > 0: the uniform fixed point of the initial state is Ra* = (a + b)/r and the total balance needs a sink.
    r: jax.Array = param(0.01, "1/s", "active ROP degradation", lo=0.0, lo_open=True, hi=RATE_MAX)
    p: jax.Array = param(0.01, "1/s", "extra active ROP loss in boundary compartments", lo=0.0, hi=RATE_MAX)
    k1: jax.Array = param(0.01, "1/s", "constant ROP activation", lo=0.0, hi=RATE_MAX)
    k2: jax.Array = param(0.015, "1/(conc^3 s)", "auxin-dependent ROP auto-activation", lo=0.0, hi=RATE_MAX)
    c: jax.Array = param(0.1, "1/s", "constant ROP inactivation", lo=0.0, hi=RATE_MAX)
    D2: jax.Array = param(1.0, "length^2/s", "inactive ROP diffusion rate", lo=0.0, hi=RATE_MAX)
    b: jax.Array = param(0.01, "conc/s", "inactive ROP production", lo=0.0, hi=RATE_MAX)
    e: jax.Array = param(0.0, "1/s", "inactive ROP degradation", lo=0.0, hi=RATE_MAX)

    def validate(self) -> "RopParams":
        """`rhjax.spec.guard_params(self)`: concrete values in their ranges, and the parameters returned with each
        traced value checked when the program runs (a caller's `jit`, `vmap` or `grad`)."""
        return guard_params(self)


class RopSystem(eqx.Module):
    """Everything the vector field needs: operator, auxin field, outline mask, parameters."""

    lap: Laplacian
    auxin: jax.Array
    boundary: jax.Array  # 1.0 on compartments with an outline wall, else 0.0
    params: RopParams


def rop_system(mesh: CellMesh, auxin, params: RopParams, boundary=None) -> RopSystem:
    """Bundle `mesh`, an auxin field `(N,)` (or a scalar) and `params` into the ODE's `args`.

    `boundary`: the weight `(N,)` of the outline loss `p` per compartment (default `mesh.boundary`: every
    compartment with an outline wall; e.g. `rhjax.mesh.cell.outline_sides(mesh)["lower"]` for one side only).
    """
    A = jnp.broadcast_to(jnp.asarray(auxin, dtype=float), (mesh.n,))
    w = mesh.boundary if boundary is None else boundary_weights(mesh, boundary)
    return RopSystem(laplacian(mesh), A, jnp.broadcast_to(jnp.asarray(w, dtype=float), (mesh.n,)), params)


def boundary_weights(mesh: CellMesh, boundary):
    """Host check of a boundary-loss weight `(N,)`: a bool mask (`rhjax.mesh.cell.outline_sides`) as 0/1, or real
    weights ≥ 0; `ParameterError` otherwise (a wrong length ended in jax's broadcast error). Traced values pass."""
    if isinstance(boundary, jax.core.Tracer):
        return boundary
    if np.asarray(boundary).dtype == bool:  # the documented mask of a side of the outline
        boundary = np.asarray(boundary, dtype=float)
    return check_array("boundary", boundary, (mesh.n,), 0.0)


def _rates(y, args: RopSystem, diffusion: bool):
    # Eqs 2–3 written once; `diffusion=False` drops the Laplacian terms (the reaction part alone).
    Ra, Ri = y
    P, A = args.params, args.auxin
    activation = Ri * (P.k1 + P.k2 * Ra**2 * A)
    da = P.D1 * args.lap.apply(Ra) if diffusion else 0.0
    di = P.D2 * args.lap.apply(Ri) if diffusion else 0.0
    dRa = da + P.a + activation - P.c * Ra - (P.r + P.p * args.boundary) * Ra
    dRi = di + P.b - P.e * Ri - activation + P.c * Ra
    return dRa, dRi


def rop_vector_field(t, y, args: RopSystem):
    """Right-hand side of Eqs 2–3 in diffrax form `f(t, y, args)`; `y = (Ra, Ri)`."""
    del t  # autonomous
    return _rates(y, args, True)


def rop_reaction(t, y, args: RopSystem):
    """The local reaction part of Eqs 2–3 (everything but `D1 ΔRa`, `D2 ΔRi`), diffrax form `f(t, y, args)`."""
    del t  # autonomous
    return _rates(y, args, False)


@eqx.filter_jit
def _uniform_fixed_point(params: RopParams, A, boundary: bool):
    P = params
    r = P.r + (P.p if boundary else 0.0)

    def ri_of(ra):
        return ((P.c + r) * ra - P.a) / (P.k1 + P.k2 * ra**2 * A)

    def g(ra):  # total balance: production = degradation
        return P.a + P.b - r * ra - P.e * ri_of(ra)

    # g > 0 where Ri* = 0 (Ra = a/(c+r')) and g = −e·Ri* ≤ 0 at Ra = (a+b)/r': bisect that bracket
    # (g need not be monotone, so Newton can stall). With e = 0 the upper end is the root.
    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        up = g(mid) > 0
        return jnp.where(up, mid, lo), jnp.where(up, hi, mid)

    hi = jnp.broadcast_to((P.a + P.b) / r, A.shape)
    lo, hi = jax.lax.fori_loop(0, 64, bisect, (jnp.broadcast_to(P.a / (P.c + r), A.shape), hi))
    ra = jnp.where(P.e == 0, (P.a + P.b) / r, 0.5 * (lo + hi))
    return ra, ri_of(ra)


def uniform_fixed_point(params: RopParams, A, *, boundary: bool = False):
    """Spatially uniform equilibrium `(Ra*, Ri*)` of the reaction terms at auxin level `A`.

    Ignores diffusion (zero on a uniform field) and, unless `boundary=True`, the outline loss `p`.
    With `e = 0`: `Ra* = (a + b)/r'`, `Ri* = (c Ra* + r' Ra* − a)/(k1 + k2 Ra*² A)`, `r' = r (+ p)`.
    With `e > 0`, `Ra*` solves the total balance `a + b = r' Ra* + e Ri*(Ra*)` by bisection. Works
    elementwise on arrays `A`; compiled once per shape of `A` (the parameters are traced).
    """
    return _uniform_fixed_point(params, jnp.asarray(A, dtype=float), bool(boundary))


def initial_state(mesh: CellMesh, auxin, params: RopParams, *, seed: int = 0, noise: float = 0.01):
    """The documented default initial condition (module docstring): `(Ra, Ri)`, each `(N,)`."""
    A = np.broadcast_to(np.asarray(auxin, dtype=float), (mesh.n,))
    ra, ri = (np.asarray(u) for u in uniform_fixed_point(params, A))
    # the start is the reaction's uniform steady state: where it does not exist the model has no steady state to
    # find (an infinite Ri, or Ra = (a + b)/r overflowing), and a solve from it ground through 2e6 rejected steps
    if not (np.all(np.isfinite(ra)) and np.all(np.isfinite(ri))):
        k = np.flatnonzero(~(np.isfinite(ra) & np.isfinite(ri)))
        raise ParameterError(
            f"the reaction has no finite uniform steady state in {k.size} of {mesh.n} compartments (first: {k[0]}, "
            f"auxin {A[k[0]]:g}: Ra* = {ra[k[0]]:.3g}, Ri* = {ri[k[0]]:.3g}): with k1 + k2·Ra*²·A = 0 (no "
            f"activation: k1 = 0 where the auxin is 0, or k1 = k2 = 0) Ri grows without bound, and a degradation r "
            f"≈ 0 makes Ra* = (a + b)/r overflow; give the parameters (or y0) a finite steady state")
    if not (np.any(ra) or np.any(ri)):
        raise ParameterError("a = b = 0: no ROP is made, the only steady state is Ra = Ri = 0 (whose relative "
                             "residual is 0/0); give a or b > 0")
    rng = np.random.default_rng(seed)
    xi = rng.standard_normal((2, mesh.n))
    # a draw below -1/noise would start a compartment at a negative concentration, which the model cannot hold
    # (and an explicit step then reads a meaningless λ_max): refused, with the largest noise this seed allows
    if noise * -xi.min() >= 1.0:
        raise ParameterError(
            f"parameter 'noise': {noise:g} makes the initial state negative (a draw of {xi.min():.3g} standard "
            f"deviations among the {xi.size} of seed {seed}); with this seed and {mesh.n} compartments it must be "
            f"< {1.0 / -xi.min():.4g}")
    return jnp.asarray(ra * (1 + noise * xi[0])), jnp.asarray(ri * (1 + noise * xi[1]))


def _flat(y):
    return jnp.concatenate([y[0], y[1]])


def _unflat(z):
    n = z.shape[0] // 2
    return z[:n], z[n:]


@eqx.filter_jit
def rop_jacobian(system: RopSystem, y) -> jax.Array:
    """Dense Jacobian `∂f/∂(Ra, Ri)` of `rop_vector_field` at `y` (`jax.jacfwd`), shape `(2N, 2N)`, order `[Ra; Ri]`."""
    return jax.jacfwd(lambda z: _flat(rop_vector_field(0.0, _unflat(z), system)))(_flat(y))


@eqx.filter_jit
def reaction_jacobian_blocks(system: RopSystem, y) -> jax.Array:
    """The local 2×2 blocks `∂reaction_i/∂(Ra_i, Ri_i)` of `rop_reaction` at `y`, shape `(N, 2, 2)`.

    The reaction is local (compartment i reads only its own state), so its Jacobian is block diagonal and
    two forward-mode products, with tangents `(1, 0)` and `(0, 1)` in every compartment, give every block.
    """
    f = lambda u: jnp.stack(rop_reaction(0.0, u, system), axis=-1)  # noqa: E731
    one, zero = jnp.ones_like(y[0]), jnp.zeros_like(y[0])
    col_a = jax.jvp(f, (tuple(y),), ((one, zero),))[1]
    col_i = jax.jvp(f, (tuple(y),), ((zero, one),))[1]
    return jnp.stack([col_a, col_i], axis=-1)


class RopJacobian(eqx.Module):
    """The exact Jacobian of Eqs 2–3 assembled from its structure, as `(t, y, system) -> (2N, 2N)` (order `[Ra; Ri]`).

    `J = [[D1 Δ + diag(∂ₐfₐ), diag(∂ᵢfₐ)], [diag(∂ₐfᵢ), D2 Δ + diag(∂ᵢfᵢ)]]`: the constant dense Laplacian
    `laplacian` (`Laplacian.to_dense()`, built once per mesh) plus the local reaction blocks
    (`reaction_jacobian_blocks`, two forward-mode products), instead of `2N` forward-mode products through
    the edge list. Equal to `rop_jacobian` (tests/test_rop_rosenbrock.py); the `jacobian` of `Rodas4`.
    """

    laplacian: jax.Array

    def __call__(self, t, y, system: RopSystem) -> jax.Array:
        del t  # autonomous
        B = reaction_jacobian_blocks(system, y)
        P, L = system.params, self.laplacian
        top = jnp.concatenate([row_scaled(P.D1, L) + jnp.diag(B[:, 0, 0]), jnp.diag(B[:, 0, 1])], axis=1)
        bottom = jnp.concatenate([jnp.diag(B[:, 1, 0]), row_scaled(P.D2, L) + jnp.diag(B[:, 1, 1])], axis=1)
        return jnp.concatenate([top, bottom], axis=0)


def rop_jacobian_pattern(lap: Laplacian) -> tuple[np.ndarray, np.ndarray]:
    """`(rows, cols)` of every entry of the Jacobian of Eqs 2–3 that can be nonzero (order `[Ra; Ri]`, host arrays):
    each wall `(i, j)` in both directions and both species, then the local couplings `Ra_k ↔ Ri_k`, then the
    diagonals. The order of `RopJacobianValues`."""
    i, j, n = np.asarray(lap.i), np.asarray(lap.j), lap.n
    k = np.arange(n)
    rows = np.concatenate([i, j, i + n, j + n, k, k + n, k, k + n])
    cols = np.concatenate([j, i, j + n, i + n, k + n, k, k, k + n])
    return rows, cols


class RopJacobianValues(eqx.Module):
    """The exact Jacobian of Eqs 2–3 as the values `(nnz,)` of `rop_jacobian_pattern(lap)`, `(t, y, system) -> J`:
    no dense matrix (the `jacobian` of `Rodas4` with a `BandedLU`). Equal to `RopJacobian` entry by entry
    (tests/test_rop_rosenbrock.py)."""

    def __call__(self, t, y, system: RopSystem) -> jax.Array:
        del t  # autonomous
        lap, P = system.lap, system.params
        B = reaction_jacobian_blocks(system, y)
        w = lap.weight
        lap_ij, lap_ji = w / lap.area[lap.i], w / lap.area[lap.j]  # Δ's off-diagonal entries (i, j) and (j, i)
        lap_kk = -(jax.ops.segment_sum(w, lap.i, lap.n) + jax.ops.segment_sum(w, lap.j, lap.n)) / lap.area
        # entry (i, j) of D·Δ is D_i Δ_ij: a per-compartment rate is read at the entry's row
        D1i, D1j, D2i, D2j = (at_rows(D, r) for D in (P.D1, P.D2) for r in (lap.i, lap.j))
        return jnp.concatenate([D1i * lap_ij, D1j * lap_ji, D2i * lap_ij, D2j * lap_ji, B[:, 0, 1], B[:, 1, 0],
                                P.D1 * lap_kk + B[:, 0, 0], P.D2 * lap_kk + B[:, 1, 1]])


@eqx.filter_jit
def _jacobian_values(system: RopSystem, y) -> jax.Array:
    """`RopJacobianValues` as one program (op by op it cost 6 ms at N = 286, a quarter of the stability check)."""
    return RopJacobianValues()(0.0, y, system)


def rop_lambda_max(system: RopSystem, y) -> float:
    """Gershgorin bound on the spectral radius of the Jacobian of Eqs 2–3 at state `y`.

    Diffusion contributes `D·λ_max(−Δ)`; the reaction adds the row sums of |∂reaction/∂y| of the
    2×2 local blocks (`reaction_jacobian_blocks`). This is the λ used for the RK4 step limit.
    """
    P = system.params
    rows = np.asarray(jnp.sum(jnp.abs(reaction_jacobian_blocks(system, y)), axis=-1))  # (N, [B,] 2): Ra row, Ri row
    lam_l = system.lap.lambda_max()
    # numpy broadcasting: also a batch-last system (fields (N, B), parameters (1, B)): the worst member
    return float(max(np.max(np.asarray(P.D1) * lam_l + rows[..., 0]), np.max(np.asarray(P.D2) * lam_l + rows[..., 1])))


def max_growth(system: RopSystem, y, *, method: str = "dense", start=None, factor: str = "superlu") -> float:
    """Largest real part of the eigenvalues of the Jacobian of Eqs 2–3 at `y` (1/s; < 0: linearly stable).

    `method="dense"`: every eigenvalue of `rop_jacobian` on the host (`numpy.linalg.eigvals`; ≈ 0.4 s at
    N = 286 with one OpenBLAS thread). `method="arnoldi"`: a few eigenvalues of the Cayley transform
    `C = (σI − J)⁻¹(σI + J)`, σ = 1/s, by ARPACK (`scipy.sparse.linalg.eigs`, one sparse LU of `σI − J`). `C` maps
    `Re λ < 0` into the unit disc and `Re λ > 0` outside it, so its largest-modulus eigenvalues always
    include an unstable one if there is one (the sign is exact), and with σ between the slow (≈ 1e-3/s) and
    fast (≈ 45/s) rates they are the slowest modes, whose largest real part is returned (equal to the dense
    value to ~1e-9 relative on Fig 2A, tests/test_rop_rosenbrock.py); the two largest `|μ|`, ≈ 0.07 s at
    N = 2,000. When the fast rates are so fast that they come out on top instead (D2 = 100: ≈ 1.6e3/s), σ moves
    up and ARPACK runs again. Up to 8 compartments: the dense method (ARPACK needs more unknowns than that).

    `start` (`"arnoldi"`): a vector `(2N,)` (Ra then Ri) near the slowest modes, ARPACK's first Krylov vector —
    e.g. the Newton polish's correction of an integrated state, along which the integration was still
    converging, i.e. the slowest modes: on Fig 2A at 286 / 1,000 / 2,000 compartments 61 shifted solves instead
    of 115–117 (one pass of a 60-vector basis), the same rate to 3e-10 relative. Default (or a zero or
    non-finite one): all ones.

    `factor` (`"arnoldi"`): how `σI − J` is factorised, `"superlu"` (scipy's sparse LU) or `"banded"` (LAPACK's band
    LU after a reverse Cuthill–McKee ordering, `rhjax.linalg.sparse.BandFactorization`: on Fig 2A's 286
    compartments, as called from here (2-vCPU EPYC), a factorisation of 0.09 against 1.2 ms and a solve with its
    matrix product 0.021 against 0.025 ms, the narrow band of a small cell). `solve_rop` and `solve_rop_batch` pass
    the band LU while the band is narrow (`rhjax.rop.solve.BAND_FLOPS_MAX`).
    """
    check_choice("method", method, ("dense", "arnoldi"))
    check_choice("factor", factor, ("superlu", "banded"))
    if method == "dense":
        return float(np.linalg.eigvals(np.asarray(rop_jacobian(system, y))).real.max())
    if system.lap.n <= 8:  # ARPACK needs k + 1 < ncv ≤ n; a 16 × 16 eigenvalue problem is free anyway
        return max_growth(system, y)
    # sparse throughout (the exact Jacobian values on their pattern, a sparse LU): ARPACK may need thousands
    # of products when slow modes cluster near μ = 1, and dense ones cost O(N²) each (19 s at N = 1000)
    from ..linalg.sparse import BandFactorization, build_pattern, to_scipy  # noqa: PLC0415

    rows, cols = rop_jacobian_pattern(system.lap)
    n = 2 * system.lap.n
    pattern = build_pattern(rows, cols, n)  # CSR; the pattern's last 2N entries are the diagonals
    J_data = np.bincount(pattern.entry_map, weights=np.asarray(_jacobian_values(system, tuple(y))),
                         minlength=pattern.nnz)
    J = to_scipy(J_data, pattern)
    diagonal = pattern.entry_map[-n:]
    band = BandFactorization(pattern) if factor == "banded" else None
    v0 = None if start is None else np.asarray(start, float).ravel()
    started = v0 is not None and v0.shape == (n,) and bool(np.all(np.isfinite(v0)) and np.any(v0))
    v0 = v0 if started else np.ones(n)
    # a start near the slowest modes converges in the first basis if it is large enough (60 vectors: one pass);
    # from all ones 40 restarts less often than 60 (115 against 117 solves on Fig 2A)
    ncv = min(60 if started else 40, n)
    sigma = 1.0
    for _ in range(4):
        shifted = -J_data
        shifted[diagonal] += sigma
        lu = (band.refactor(shifted) if band is not None
              else scipy.sparse.linalg.splu(to_scipy(shifted, pattern).tocsc()))
        op = scipy.sparse.linalg.LinearOperator((n, n), matvec=lambda v, lu=lu, s=sigma: lu.solve(s * v + J @ v),
                                                dtype=float)
        # k = 2: the largest |μ| (an unstable mode, or a complex pair of them, is always among the top two) is
        # all the sign needs. Asking for 4 made ARPACK resolve the 3rd and 4th inside the cluster of fast modes
        # near μ = −1: at N = 2,000 1,460 products at tol 1e-6 (0.94 s), against 117 at tol 1e-10 for k = 2
        # (0.07 s; 79 at 1e-6, but 1e-10 keeps the value within 1e-8 of the dense one); ncv 40 (20: 146)
        try:
            mu = scipy.sparse.linalg.eigs(op, k=2, which="LM", tol=1e-10, ncv=ncv, v0=v0, return_eigenvectors=False)
        except scipy.sparse.linalg.ArpackError as exc:  # e.g. a Jacobian of 1e300 rates (found by probing)
            raise StabilityError(f"the stability check could not run at this state (ARPACK: {str(exc)[:60]}...): "
                                 f"the Jacobian's entries span {np.nanmin(np.abs(J_data)):.3g} to "
                                 f"{np.nanmax(np.abs(J_data)):.3g}; the parameters are far outside the model's "
                                 f"range") from None
        lam = sigma * (mu - 1) / (mu + 1)
        top = float(lam.real.max())
        # A fast mode (Re λ < −σ) among the largest |μ| means the fast rates crowd μ = −1 more closely than
        # the slow ones crowd μ = 1 (e.g. D2 = 100: λ ≈ −1.6e3 at |μ| = 0.9988 against the slowest −0.013 at
        # 0.974): the sign is still exact, the value is not the slowest rate. Move σ to the geometric mean of
        # σ and that rate, which puts the slow modes nearer μ = 1 than the fast ones, and look again.
        if top > -sigma:  # (an unstable mode, top ≥ 0, stops here too)
            break
        sigma = float(np.sqrt(sigma * -top))
    return top
