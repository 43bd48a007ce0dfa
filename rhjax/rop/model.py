"""Auxin-driven ROP activation (paper Eqs 2–3) on a compartment mesh.

    dRa/dt = D1 ΔRa + a + Ri (k1 + k2 Ra² A) − c Ra − (r + p·[i on outline]) Ra
    dRi/dt = D2 ΔRi + b − e Ri − Ri (k1 + k2 Ra² A) + c Ra

Ra (active, membrane bound, slow D1) is the self-activating species, Ri (inactive, cytosolic, fast
D2) the substrate it depletes. The state is the tuple `(Ra, Ri)` of `(N,)` arrays.

**Steady-state criterion** (all solvers): the residual is `max_i |dy_i/dt| / max_i |y_i|`
(units 1/s, over both species), and a run has reached equilibrium when it is `≤ steady_tol`.

**Newton polish** (default for `solver="rk4"`, `polish=True`): RK4 runs only until the residual is
`≤ polish_tol` (default 1e-5, i.e. the pattern has formed and only drifts slowly), then Newton's
method (`rop_steady_state_newton`'s iteration) solves for the equilibrium of that basin. The result
is accepted only if (i) Newton reaches `residual ≤ steady_tol`, (ii) the Jacobian there has no
eigenvalue with positive real part (`max_growth < 0`: a linearly stable equilibrium, not a saddle
that the transient was passing), and (iii) Newton moved `Ra` by at most `polish_max_change` (relative
to `max Ra`). Otherwise RK4 simply continues to `steady_tol` from where it stopped (the unpolished
behaviour). The slow final drift of the patch (Fig 2A: t ≈ 1.7e3 → 8.1e3 for residual 1e-5 → 1e-8,
slowest decay rate ≈ 2e-3/s) is what Newton skips; the equilibrium is the same one (to ~1e-6
relative, see tests/test_rop.py).

**Initial condition** (`y0=None`): the interior uniform fixed point for the local auxin level
(`uniform_fixed_point(params, A)`, elementwise) multiplied by `1 + noise·ξ`, ξ standard normal
from `numpy.random.default_rng(seed)`, independently per compartment and species (noise = 1 %).
"""

from __future__ import annotations

import time
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..mesh.cell import CellMesh
from ..errors import ConvergenceError, ParameterError, StabilityError, check_array, check_choice, check_int, check_real
from .transport import Laplacian, laplacian

RK4_STABILITY = 2.785  # real-axis stability limit of classical RK4: |1 + z + z²/2 + z³/6 + z⁴/24| ≤ 1


class RopParams(eqx.Module):
    """Parameters of Eqs 2–3 (Table 1, identical for Figs 2A–D).

    `D1` 0.01 and `D2` 1.0 (length²/s): diffusion of active / inactive ROP; `a` 0 (conc/s): active
    production; `r` 0.01 (1/s): active degradation; `p` 0.01 (1/s): extra active degradation on
    compartments on the cell outline; `k1` 0.01 (1/s): constant activation; `k2` 0.015
    (1/(conc³ s)): auxin-dependent autoactivation; `c` 0.1 (1/s): inactivation; `b` 0.01 (conc/s):
    inactive production; `e` 0 (1/s): inactive degradation.
    """

    D1: float | jax.Array = 0.01
    a: float | jax.Array = 0.0
    r: float | jax.Array = 0.01
    p: float | jax.Array = 0.01
    k1: float | jax.Array = 0.01
    k2: float | jax.Array = 0.015
    c: float | jax.Array = 0.1
    D2: float | jax.Array = 1.0
    b: float | jax.Array = 0.01
    e: float | jax.Array = 0.0

    def validate(self) -> "RopParams":
        """Check concrete values are finite and ≥ 0 (traced values pass through)."""
        for name in ("D1", "a", "r", "p", "k1", "k2", "c", "D2", "b", "e"):
            v = getattr(self, name)
            if not isinstance(v, jax.core.Tracer):
                # r > 0: the uniform state Ra* = (a + b)/r and the total ROP balance need a sink.
                check_real(name, v, 0.0, lo_open=(name == "r"))
        return self


class RopSystem(eqx.Module):
    """Everything the vector field needs: operator, auxin field, outline mask, parameters."""

    lap: Laplacian
    auxin: jax.Array
    boundary: jax.Array  # 1.0 on compartments with an outline wall, else 0.0
    params: RopParams


def rop_system(mesh: CellMesh, auxin, params: RopParams) -> RopSystem:
    """Bundle `mesh`, an auxin field `(N,)` (or a scalar) and `params` into the ODE's `args`."""
    A = jnp.broadcast_to(jnp.asarray(auxin, dtype=float), (mesh.n,))
    return RopSystem(laplacian(mesh), A, jnp.asarray(mesh.boundary, dtype=float), params)


def _field_of_state(system, y):
    return rop_vector_field(0.0, y, system)


def rop_vector_field(t, y, args: RopSystem):
    """Right-hand side of Eqs 2–3 in diffrax form `f(t, y, args)`; `y = (Ra, Ri)`."""
    del t
    Ra, Ri = y
    P, A = args.params, args.auxin
    activation = Ri * (P.k1 + P.k2 * Ra**2 * A)
    dRa = P.D1 * args.lap.apply(Ra) + P.a + activation - P.c * Ra - (P.r + P.p * args.boundary) * Ra
    dRi = P.D2 * args.lap.apply(Ri) + P.b - P.e * Ri - activation + P.c * Ra
    return dRa, dRi


def uniform_fixed_point(params: RopParams, A, *, boundary: bool = False):
    """Spatially uniform equilibrium `(Ra*, Ri*)` of the reaction terms at auxin level `A`.

    Ignores diffusion (zero on a uniform field) and, unless `boundary=True`, the outline loss `p`.
    With `e = 0`: `Ra* = (a + b)/r'`, `Ri* = (c Ra* + r' Ra* − a)/(k1 + k2 Ra*² A)`, `r' = r (+ p)`.
    With `e > 0`, `Ra*` solves the total balance `a + b = r' Ra* + e Ri*(Ra*)` by bisection. Works
    elementwise on arrays `A`.
    """
    P = params
    A = jnp.asarray(A, dtype=float)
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


def _max_abs(tree):
    return jnp.max(jnp.stack([jnp.max(jnp.abs(x)) for x in jax.tree_util.tree_leaves(tree)]))


def _residual(f, y):
    return _max_abs(f) / _max_abs(y)


def _check_dt(dt, lam: float, what: str) -> float:
    limit = RK4_STABILITY / lam
    if dt is None:
        return 0.8 * limit
    dt = check_real("dt", dt, 0.0, lo_open=True)
    if dt > limit:
        raise StabilityError(
            f"RK4 step dt={dt:g} is beyond the stability limit dt·λ_max ≤ {RK4_STABILITY} of {what}: "
            f"λ_max = {lam:.4g}, so dt must be ≤ {limit:.4g} (dt·λ_max = {dt * lam:.3g})"
        )
    return dt


def rk4_step(f, y, dt):
    """One classical RK4 step of the autonomous `dy/dt = f(y)` (y any pytree)."""
    add = lambda u, *vs: jax.tree_util.tree_map(lambda u0, *w: u0 + sum(w), u, *vs)  # noqa: E731
    sc = lambda s, v: jax.tree_util.tree_map(lambda w: s * w, v)  # noqa: E731
    k1 = f(y)
    k2 = f(add(y, sc(dt / 2, k1)))
    k3 = f(add(y, sc(dt / 2, k2)))
    k4 = f(add(y, sc(dt, k3)))
    return add(y, sc(dt / 6, k1), sc(dt / 3, k2), sc(dt / 3, k3), sc(dt / 6, k4))


@eqx.filter_jit
def _rk4_steady(f, y0, dt, tol, t_max, check_every):
    """Fixed-step RK4 until `_residual ≤ tol` (tested every `check_every` steps) or `t_max`."""
    max_chunks = jnp.ceil(t_max / (dt * check_every))

    def cond(c):
        _, k, res = c
        return (res > tol) & (k < max_chunks)  # a NaN residual also stops the loop

    def body(c):
        y, k, _ = c
        y = jax.lax.fori_loop(0, check_every, lambda _, u: rk4_step(f, u, dt), y)
        return y, k + 1, _residual(f(y), y)

    y, k, res = jax.lax.while_loop(cond, body, (y0, jnp.asarray(0.0), _residual(f(y0), y0)))
    return y, k * check_every * dt, res, k * check_every


_rk4_tableau = diffrax.ButcherTableau(
    c=np.array([0.5, 0.5, 1.0]),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    b_error=np.zeros(4),  # no embedded method: use only with a constant step
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
)


class RK4(diffrax.AbstractERK):
    """Classical 4th-order Runge–Kutta (diffrax 0.7 has none). Constant step sizes only."""

    tableau: ClassVar[diffrax.ButcherTableau] = _rk4_tableau
    interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        return 4


class RopSolution(eqx.Module):
    """Result of `solve_rop`.

    `Ra`, `Ri`: final fields `(N,)`; `t_equilibrium`: simulated time integrated (with the Newton
    polish: the time at which RK4's residual fell below `polish_tol` and Newton took over);
    `residual`: the relative residual of the module docstring of the returned state (after the
    polish, if any); `n_steps`: accepted steps (RK4: steps taken); `solver`: its name;
    `converged`: `residual ≤ steady_tol`; `wall_time`: seconds (with compile); `polished`: the
    returned state is the Newton-polished one; `max_growth`: largest real part of the Jacobian's
    eigenvalues at the returned state (1/s; < 0 = linearly stable), computed only when a polish
    was attempted, else NaN.
    """

    Ra: jax.Array
    Ri: jax.Array
    t_equilibrium: float
    residual: float
    n_steps: int
    solver: str = eqx.field(static=True)
    converged: bool
    wall_time: float = 0.0
    polished: bool = False
    max_growth: float = float("nan")


SOLVERS = ("rk4", "rk4-diffrax", "tsit5", "dopri5", "kvaerno5")


def rop_lambda_max(system: RopSystem, y) -> float:
    """Gershgorin bound on the spectral radius of the Jacobian of Eqs 2–3 at state `y`.

    Diffusion contributes `D·λ_max(−Δ)`; the reaction adds the row sums of |∂reaction/∂y| of the
    2×2 local blocks. This is the λ used for the RK4 step limit.
    """
    P = system.params
    Ra, Ri = (np.asarray(u) for u in y)
    A, bnd = np.asarray(system.auxin), np.asarray(system.boundary)
    lam_l = system.lap.lambda_max()
    g = float(P.k1) + float(P.k2) * Ra**2 * A
    dact = 2 * float(P.k2) * Ra * A * Ri
    row_a = np.abs(dact - float(P.c) - float(P.r) - float(P.p) * bnd) + g
    row_i = np.abs(float(P.c) - dact) + g + float(P.e)
    return float(max(float(P.D1) * lam_l + row_a.max(), float(P.D2) * lam_l + row_i.max()))


def initial_state(mesh: CellMesh, auxin, params: RopParams, *, seed: int = 0, noise: float = 0.01):
    """The documented default initial condition (module docstring)."""
    A = np.broadcast_to(np.asarray(auxin, dtype=float), (mesh.n,))
    ra, ri = (np.asarray(u) for u in uniform_fixed_point(params, A))
    rng = np.random.default_rng(seed)
    xi = rng.standard_normal((2, mesh.n))
    return jnp.asarray(ra * (1 + noise * xi[0])), jnp.asarray(ri * (1 + noise * xi[1]))


def solve_rop(
    mesh: CellMesh,
    auxin,
    params: RopParams = RopParams(),
    *,
    solver: str = "rk4",
    dt: float | None = None,
    rtol: float = 1e-6,
    atol: float = 1e-9,
    steady_tol: float = 1e-8,
    t_max: float = 2e5,
    y0=None,
    seed: int = 0,
    noise: float = 0.01,
    check_every: int = 200,
    max_steps: int = 2_000_000,
    throw: bool = False,
    polish: bool = True,
    polish_tol: float = 1e-5,
    polish_max_change: float = 0.05,
) -> RopSolution:
    """Integrate Eqs 2–3 from `y0` until steady state.

    **Main arguments:**

    - `mesh`: the `CellMesh`.
    - `auxin`: auxin field `(N,)` (e.g. `auxin_equilibrium(mesh, AuxinParams())`) or a scalar.
    - `params`: `RopParams`.
    - `solver`: `"rk4"` (paper's method: classical RK4, constant step, hand-written `while_loop`
      testing the steady state every `check_every` steps), `"rk4-diffrax"` (the same scheme through
      diffrax with a steady-state `Event`), `"tsit5"`, `"dopri5"` (adaptive explicit, PID
      controller), `"kvaerno5"` (adaptive implicit, stiff).

    **Other arguments:**

    - `dt`: RK4 step; default 0.8× the stability limit `2.785/λ` with λ from `rop_lambda_max` at
      `y0`; a larger step raises `StabilityError`. For adaptive solvers: the initial step.
    - `rtol`, `atol`: adaptive step-size tolerances.
    - `steady_tol`: equilibrium when the relative residual (module docstring) is ≤ this.
    - `t_max`: give up at this time; `max_steps`: step cap for diffrax solvers.
    - `y0`: initial `(Ra, Ri)`; default `initial_state(mesh, auxin, params, seed=seed, noise=noise)`.
    - `throw`: raise `ConvergenceError` instead of returning `converged=False`.
    - `polish`, `polish_tol`, `polish_max_change`: the Newton polish of the module docstring (only
      for `solver="rk4"`; `polish=False` is plain RK4 to `steady_tol`). No effect when
      `polish_tol ≤ steady_tol`.

    **Returns:** a `RopSolution`. A state that turned non-finite raises `StabilityError`.
    """
    check_choice("solver", solver, SOLVERS)
    params.validate()
    steady_tol = check_real("steady_tol", steady_tol, 0.0, lo_open=True)
    t_max = check_real("t_max", t_max, 0.0, lo_open=True)
    check_every = check_int("check_every", check_every, 1)
    if not isinstance(mesh, CellMesh):
        raise ParameterError(f"parameter 'mesh': must be a rhjax.mesh.cell.CellMesh, got {type(mesh).__name__}")
    auxin = check_array("auxin", auxin, (mesh.n,), 0.0, allow_scalar=True)
    check_int("seed", seed, 0)
    check_real("noise", noise, 0.0)
    if y0 is not None:
        if not isinstance(y0, (tuple, list)) or len(y0) != 2:
            raise ParameterError(f"parameter 'y0': must be a pair (Ra, Ri) of ({mesh.n},) arrays")
        y0 = tuple(check_array(f"y0[{k}]", v, (mesh.n,), 0.0) for k, v in enumerate(y0))
    system = rop_system(mesh, auxin, params)
    if y0 is None:
        y0 = initial_state(mesh, system.auxin, params, seed=seed, noise=noise)
    y0 = tuple(jnp.asarray(u, dtype=float) for u in y0)
    if len(y0) != 2 or any(u.shape != (mesh.n,) for u in y0):
        raise ParameterError(f"y0 must be a pair of ({mesh.n},) arrays")
    lam = rop_lambda_max(system, y0)
    # a Partial (a pytree: static function, traced `system`) so that the jitted loops are compiled
    # once per mesh size, not once per call as a fresh closure would be
    f = jax.tree_util.Partial(_field_of_state, system)

    tic = time.perf_counter()
    polished, growth = False, float("nan")
    if solver == "rk4":
        dt = _check_dt(dt, lam, "the ROP system (D2·λ_max(−Δ) + reaction)")
        polish_tol = check_real("polish_tol", polish_tol, 0.0, lo_open=True)
        polish_max_change = check_real("polish_max_change", polish_max_change, 0.0, lo_open=True)
        first_tol = max(polish_tol, steady_tol) if polish else steady_tol
        y, t, res, n = _rk4_steady(f, y0, dt, jnp.asarray(first_tol), jnp.asarray(t_max), check_every)
        if first_tol > steady_tol and float(res) <= first_tol:
            y_new, res_new = _polish(system, y, steady_tol)
            change = float(jnp.max(jnp.abs(y_new[0] - y[0])) / jnp.max(jnp.abs(y[0])))
            if float(res_new) <= steady_tol and change <= polish_max_change:
                growth = _max_growth(system, y_new)
                polished = growth < 0
            if polished:
                y, res = y_new, res_new
            else:  # a saddle, a far jump or no convergence: keep stepping, as without the polish
                y, t2, res, n2 = _rk4_steady(f, y, dt, jnp.asarray(steady_tol),
                                             jnp.asarray(t_max - float(t)), check_every)
                t, n = t + t2, n + n2
    else:
        y, t, res, n = _solve_diffrax(system, y0, solver, dt, lam, rtol, atol, steady_tol, t_max, max_steps)
    y = tuple(jax.block_until_ready(u) for u in y)
    wall = time.perf_counter() - tic
    res = float(res)
    if not (np.isfinite(res) and all(bool(jnp.all(jnp.isfinite(u))) for u in y)):
        raise StabilityError(
            f"ROP state became non-finite with solver {solver!r} (dt={dt}); RK4 limit at y0 is "
            f"dt ≤ {RK4_STABILITY / lam:.4g} and the Jacobian grows as the pattern sharpens: use a smaller dt"
        )
    converged = res <= steady_tol
    if throw and not converged:
        raise ConvergenceError(
            f"ROP not at steady state by t={float(t):g} (solver {solver}): residual {res:.3g} > {steady_tol:g}",
            iterations=int(n), residual=res,
        )
    return RopSolution(y[0], y[1], float(t), res, int(n), solver, bool(converged), wall, polished, growth)


def _polish(system: RopSystem, y, steady_tol: float):
    """Newton from `y` to `residual ≤ min(1e-13, steady_tol/100)`; returns `((Ra, Ri), residual)`.

    At most 25 iterations: from `polish_tol = 1e-5` it takes a handful (quadratic convergence), and a
    start outside the basin should fall back to RK4 quickly rather than grind through step halvings.
    """
    n = system.auxin.shape[0]
    z, res = _newton(system, jnp.concatenate([y[0], y[1]]), min(1e-13, steady_tol / 100), 25)
    return (z[:n], z[n:]), res


def _max_growth(system: RopSystem, y) -> float:
    """Largest real part of the eigenvalues of the Jacobian of Eqs 2–3 at `y`.

    The 2N × 2N Jacobian is assembled analytically in numpy (no tracing or compilation) and its
    spectrum computed densely (`numpy.linalg.eigvals`; ≈ 0.4 s at N = 286 with one OpenBLAS thread,
    several seconds when OpenBLAS threads oversubscribe a loaded 2-core machine).
    """
    P = system.params
    Ra, Ri = (np.asarray(u, dtype=float) for u in y)
    A, bnd = np.asarray(system.auxin), np.asarray(system.boundary)
    L = system.lap.to_scipy().toarray()
    g = float(P.k1) + float(P.k2) * Ra**2 * A
    d = 2 * float(P.k2) * Ra * A * Ri
    J = np.block([[float(P.D1) * L + np.diag(d - float(P.c) - float(P.r) - float(P.p) * bnd), np.diag(g)],
                  [np.diag(float(P.c) - d), float(P.D2) * L - np.diag(g + float(P.e))]])
    return float(np.linalg.eigvals(J).real.max())


def _solve_diffrax(system, y0, solver, dt, lam, rtol, atol, steady_tol, t_max, max_steps):
    term = diffrax.ODETerm(rop_vector_field)
    norm = lambda u: _max_abs(u)  # noqa: E731
    event = diffrax.Event(diffrax.steady_state_event(rtol=steady_tol, atol=0.0, norm=norm))
    if solver == "rk4-diffrax":
        dt = _check_dt(dt, lam, "the ROP system (D2·λ_max(−Δ) + reaction)")
        slv, ctrl = RK4(), diffrax.ConstantStepSize()
    else:
        slv = {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "kvaerno5": diffrax.Kvaerno5}[solver]()
        ctrl = diffrax.PIDController(rtol=rtol, atol=atol, pcoeff=0.3, icoeff=0.4, norm=norm)
        dt = RK4_STABILITY / lam if dt is None else dt
    sol = _diffeqsolve(term, slv, ctrl, event, y0, system, dt, t_max, max_steps)
    y = tuple(u[-1] for u in sol.ys)
    res = _residual(rop_vector_field(0.0, y, system), y)
    return y, sol.ts[-1], res, sol.stats["num_accepted_steps"]


@eqx.filter_jit
def _diffeqsolve(term, slv, ctrl, event, y0, system, dt, t_max, max_steps):
    return diffrax.diffeqsolve(
        term, slv, t0=0.0, t1=t_max, dt0=dt, y0=y0, args=system, saveat=diffrax.SaveAt(t1=True),
        stepsize_controller=ctrl, event=event, max_steps=max_steps, throw=False,
    )


def _flat_field(system: RopSystem):
    n = system.auxin.shape[0]

    def F(z):
        dRa, dRi = rop_vector_field(0.0, (z[:n], z[n:]), system)
        return jnp.concatenate([dRa, dRi])

    return F


def rop_steady_state_newton(mesh: CellMesh, auxin, params: RopParams, y0, *, tol: float = 1e-13,
                            max_iter: int = 50):
    """Polish an approximate equilibrium `y0 = (Ra, Ri)` by Newton's method on Eqs 2–3.

    Dense Jacobian (`jax.jacfwd`, 2N × 2N) and LU solve, with step halving while `‖F‖∞` does not
    decrease. Converges to the equilibrium whose basin `y0` is in, i.e. the same pattern a time
    stepper reached. Implemented with `jax.lax.custom_root`, so gradients w.r.t. `auxin` and
    `params` come from the implicit function theorem (one adjoint solve), not by unrolling.

    **Returns:** `(Ra, Ri)`; raises `ConvergenceError` if `max_i |dy_i/dt| > tol·max_i |y_i|`.
    """
    params.validate()
    system = rop_system(mesh, auxin, params)
    z0 = jnp.concatenate([jnp.asarray(y0[0], dtype=float), jnp.asarray(y0[1], dtype=float)])
    z, res = _newton(system, z0, tol, max_iter)
    n = mesh.n
    if not isinstance(res, jax.core.Tracer) and not float(res) <= tol:
        raise ConvergenceError(f"Newton polish did not converge: relative residual {float(res):.3g} > {tol:g}",
                               iterations=max_iter, residual=float(res))
    return z[:n], z[n:]


@eqx.filter_jit
def _newton(system, z0, tol, max_iter):
    F = _flat_field(system)

    def solve(F, z0):
        def step(c):
            z, k, _ = c
            Fz = F(z)
            dz = jnp.linalg.solve(jax.jacfwd(F)(z), -Fz)
            f0 = jnp.max(jnp.abs(Fz))

            def shrink(s):  # halve until ‖F‖∞ does not grow (at most 10 times)
                return s[0] / 2, s[1] + 1

            s, _ = jax.lax.while_loop(
                lambda s: (jnp.max(jnp.abs(F(z + s[0] * dz))) > f0) & (s[1] < 10), shrink, (1.0, 0))
            z = z + s * dz
            return z, k + 1, jnp.max(jnp.abs(F(z))) / jnp.max(jnp.abs(z))

        def cond(c):
            return (c[2] > tol) & (c[1] < max_iter)

        return jax.lax.while_loop(cond, step, (z0, 0, jnp.max(jnp.abs(F(z0))) / jnp.max(jnp.abs(z0))))[0]

    def tangent_solve(g, y):
        return jnp.linalg.solve(jax.jacfwd(g)(y), y)

    z = jax.lax.custom_root(F, z0, solve, tangent_solve)
    return z, jnp.max(jnp.abs(F(z))) / jnp.max(jnp.abs(z))
