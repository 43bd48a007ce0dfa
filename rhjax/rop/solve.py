"""Integrate Eqs 2–3 to equilibrium (`solve_rop`) and polish an equilibrium by Newton's method.

**Steady-state criterion** (all solvers): the residual is `max_i |dy_i/dt| / max_i |y_i|`
(units 1/s, over both species; `rhjax.rop.rk4.relative_residual`), and a run has reached
equilibrium when it is `≤ steady_tol`.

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

**Initial condition** (`y0=None`): `rhjax.rop.model.initial_state`.
"""

from __future__ import annotations

import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ConvergenceError, ParameterError, StabilityError, check_array, check_choice, check_int, check_real
from ..mesh.cell import CellMesh
from .etdrk4 import ETDRK4, spectral_diffusion
from .model import (RopParams, RopSystem, initial_state, max_growth, rop_lambda_max, rop_reaction, rop_system,
                    rop_vector_field)
from .rk4 import RK4, RK4_STABILITY, check_rk4_step, max_abs, relative_residual, rk4_until_steady

__all__ = ["SOLVERS", "RopSolution", "SteadyState", "newton_polish", "rop_steady_state_newton", "solve_rop"]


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


SOLVERS = ("rk4", "etdrk4", "rk4-diffrax", "tsit5", "dopri5", "kvaerno5")
_ROP = "the ROP system (D2·λ_max(−Δ) + reaction)"


def _field_of_state(system, y):
    return rop_vector_field(0.0, y, system)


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
      testing the steady state every `check_every` steps), `"etdrk4"` (exponential ETDRK4,
      `rhjax.rop.etdrk4`: diffusion exact in the eigenbasis of the mesh, reaction explicit, adaptive
      step with an embedded error estimate; on Fig 2A's cell it is limited by the reaction's own
      stiffness, ≈ 12/s at the patch, see benchmarks/README.md), `"rk4-diffrax"` (the same RK4 through
      diffrax with a steady-state `Event`), `"tsit5"`, `"dopri5"` (adaptive explicit, PID
      controller), `"kvaerno5"` (adaptive implicit, stiff).

    **Other arguments:**

    - `dt`: RK4 step; default 0.8× the stability limit `2.785/λ` with λ from `rop_lambda_max` at
      `y0`; a larger step raises `StabilityError`. For adaptive solvers (`etdrk4` included): the
      initial step (default `2.785/λ`).
    - `rtol`, `atol`: adaptive step-size tolerances (`etdrk4`: RMS norm; 1e-6 follows the RK4
      trajectory into the same basin on every Fig 2 scene, tests/test_rop_fast.py; looser steps sit at
      the reaction's stability edge and the residual stalls).
    - `steady_tol`: equilibrium when the relative residual (module docstring) is ≤ this.
    - `t_max`: give up at this time; `max_steps`: step cap for diffrax solvers.
    - `y0`: initial `(Ra, Ri)`; default `initial_state(mesh, auxin, params, seed=seed, noise=noise)`.
    - `throw`: raise `ConvergenceError` instead of returning `converged=False`.
    - `polish`, `polish_tol`, `polish_max_change`: the Newton polish of the module docstring (for
      `solver="rk4"` and `"etdrk4"`; `polish=False` integrates to `steady_tol`). No effect when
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
    lam = rop_lambda_max(system, y0)
    # a Partial (a pytree: static function, traced `system`) so that the jitted loops are compiled
    # once per mesh size, not once per call as a fresh closure would be
    f = jax.tree_util.Partial(_field_of_state, system)

    tic = time.perf_counter()
    polished, growth = False, float("nan")
    if solver in ("rk4", "etdrk4"):
        if solver == "rk4":
            dt = check_rk4_step(dt, lam, _ROP)
            advance = lambda y, tol, t_left: rk4_until_steady(f, y, dt, tol, t_left, check_every)  # noqa: E731
        else:
            etd = _etdrk4_solver(system)
            dt = RK4_STABILITY / lam if dt is None else check_real("dt", dt, 0.0, lo_open=True)
            advance = lambda y, tol, t_left: _solve_etdrk4(etd, system, y, dt, rtol, atol, tol, t_left,  # noqa: E731
                                                           max_steps)
        polish_tol = check_real("polish_tol", polish_tol, 0.0, lo_open=True)
        polish_max_change = check_real("polish_max_change", polish_max_change, 0.0, lo_open=True)
        first_tol = max(polish_tol, steady_tol) if polish else steady_tol
        y, t, res, n = advance(y0, first_tol, t_max)
        if first_tol > steady_tol and float(res) <= first_tol:
            y_new, res_new = newton_polish(system, y, steady_tol)
            change = float(jnp.max(jnp.abs(y_new[0] - y[0])) / jnp.max(jnp.abs(y[0])))
            if float(res_new) <= steady_tol and change <= polish_max_change:
                growth = max_growth(system, y_new)
                polished = growth < 0
            if polished:
                y, res = y_new, res_new
            else:  # a saddle, a far jump or no convergence: keep stepping, as without the polish
                y, t2, res, n2 = advance(y, steady_tol, t_max - float(t))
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


def newton_polish(system: RopSystem, y, steady_tol: float):
    """Newton from `y` to `residual ≤ min(1e-13, steady_tol/100)`; returns `((Ra, Ri), residual)`.

    At most 25 iterations: from `polish_tol = 1e-5` it takes a handful (quadratic convergence), and a
    start outside the basin should fall back to RK4 quickly rather than grind through step halvings.
    """
    n = system.auxin.shape[0]
    z, res = _newton(system, jnp.concatenate([y[0], y[1]]), jnp.asarray(min(1e-13, steady_tol / 100)), 25)
    return (z[:n], z[n:]), res


class SteadyState(eqx.Module):
    """diffrax `Event` condition: `max|f(y)| < tol · max|y|` (the module docstring's criterion), `f` the full
    right-hand side as the solver sees it (`solver.func`). `tol` is an array, so a new value compiles nothing
    (`diffrax.steady_state_event` builds a fresh closure per call, which `eqx.filter_jit` would recompile)."""

    tol: jax.Array

    def __call__(self, t, y, args, *, terms, solver, **kwargs):
        return max_abs(solver.func(terms, t, y, args)) < self.tol * max_abs(y)


def _solve_diffrax(system, y0, solver, dt, lam, rtol, atol, steady_tol, t_max, max_steps):
    term = diffrax.ODETerm(rop_vector_field)
    if solver == "rk4-diffrax":
        dt = check_rk4_step(dt, lam, _ROP)
        slv, ctrl = RK4(), diffrax.ConstantStepSize()
    else:
        slv = {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "kvaerno5": diffrax.Kvaerno5}[solver]()
        ctrl = diffrax.PIDController(rtol=jnp.asarray(rtol, dtype=float), atol=jnp.asarray(atol, dtype=float),
                                     pcoeff=0.3, icoeff=0.4, norm=max_abs)
        dt = RK4_STABILITY / lam if dt is None else dt
    return _integrate(term, slv, ctrl, system, y0, dt, steady_tol, t_max, max_steps)


def _integrate(term, slv, ctrl, system, y0, dt, steady_tol, t_max, max_steps):
    """`diffeqsolve` from `y0` until the steady-state criterion `≤ steady_tol` (an `Event`) or `t_max`;
    `(y, t, residual, accepted steps)`. Every number goes in as an array: new values compile nothing."""
    event = diffrax.Event(SteadyState(jnp.asarray(steady_tol, dtype=float)))
    sol = _diffeqsolve(term, slv, ctrl, event, tuple(y0), system, jnp.asarray(dt, dtype=float),
                       jnp.asarray(t_max, dtype=float), max_steps)
    y = tuple(u[-1] for u in sol.ys)
    return y, sol.ts[-1], relative_residual(rop_vector_field(0.0, y, system), y), sol.stats["num_accepted_steps"]


@eqx.filter_jit
def _diffeqsolve(term, slv, ctrl, event, y0, system, dt, t_max, max_steps):
    return diffrax.diffeqsolve(
        term, slv, t0=0.0, t1=t_max, dt0=dt, y0=y0, args=system, saveat=diffrax.SaveAt(t1=True),
        stepsize_controller=ctrl, event=event, max_steps=max_steps, throw=False,
    )


def _etdrk4_solver(system: RopSystem) -> ETDRK4:
    """ETDRK4 for Eqs 2–3: diffusion `(D1 Δ, D2 Δ)` exact in the eigenbasis of the mesh, the reaction explicit."""
    return ETDRK4(spectral_diffusion(system.lap), (system.params.D1, system.params.D2))


def _solve_etdrk4(etd, system, y0, dt, rtol, atol, steady_tol, t_max, max_steps):
    # RMS error norm (diffrax's default): the error is weighed over the whole field, not at its worst compartment
    ctrl = diffrax.PIDController(rtol=jnp.asarray(rtol, dtype=float), atol=jnp.asarray(atol, dtype=float),
                                 pcoeff=0.3, icoeff=0.4)
    return _integrate(diffrax.ODETerm(rop_reaction), etd, ctrl, system, y0, dt, steady_tol, t_max, max_steps)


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
    z, res = _newton(system, z0, jnp.asarray(tol, dtype=float), max_iter)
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
