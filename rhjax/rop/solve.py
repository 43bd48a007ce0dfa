"""Integrate Eqs 2–3 to equilibrium (`solve_rop`) and polish an equilibrium by Newton's method.

**Steady-state criterion** (all solvers): the residual is `max_i |dy_i/dt| / max_i |y_i|`
(units 1/s, over both species; `rhjax.rop.rk4.relative_residual`), and a run has reached
equilibrium when it is `≤ steady_tol`.

**Newton polish** (default for `solver="rk4"`, `polish=True`): RK4 runs only until the residual is
`≤ polish_tol` (`POLISH_TOL`: 1e-5 for RK4, i.e. the pattern has formed and only drifts slowly; 1e-6 for
Rodas4, whose steps cross the slow tail cheaply and hand Newton a start inside its quadratic basin), then Newton's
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
import warnings
from concurrent.futures import ThreadPoolExecutor

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import (ConvergenceError, ParameterError, StabilityError, check_array, check_bool, check_call,
                      check_choice, check_int, check_real)
from ..linalg import dense
from ..mesh.cell import CellMesh
from ..resources import usable_cores
from ..spec import check_param_shapes, check_params
from .etdrk4 import ETDRK4, spectral_diffusion
from .model import (RopJacobian, RopJacobianValues, RopParams, RopSystem, boundary_weights, initial_state, max_growth,
                    rop_lambda_max, rop_reaction, reaction_jacobian_blocks, rop_jacobian_pattern, rop_system,
                    rop_vector_field)
from .rosenbrock import BandedLU, DenseLU, HostBandLU, Rodas4, SparseLU
from .transport import Laplacian
from .rk4 import RK4, RK4_STABILITY, check_rk4_step, max_abs, relative_residual, rk4_until_steady

__all__ = ["BAND_FLOPS_MAX", "LINEAR_SOLVERS", "POLISH_TOL", "RODAS4_FIRST_STEP", "RODAS4_I_GAIN", "RODAS4_RTOL",
           "RODAS4_RTOL_UNPOLISHED", "SOLVERS", "RopBatch", "RopSolution", "SteadyState", "band_flops", "newton_polish",
           "reaction_time_step", "rodas4_controller", "rop_linear_solver", "rop_steady_state_newton", "solve_rop",
           "solve_rop_batch"]


class RopSolution(eqx.Module):
    """Result of `solve_rop`.

    `Ra`, `Ri`: final fields `(N,)`; `t_equilibrium`: simulated time integrated (with the Newton
    polish: the time at which RK4's residual fell below `polish_tol` and Newton took over);
    `residual`: the relative residual of the module docstring of the returned state (after the
    polish, if any); `n_steps`: accepted steps (RK4: steps taken); `solver`: its name;
    `converged`: `residual ≤ steady_tol`; `wall_time`: seconds (with compile); `polished`: the
    returned state is the Newton-polished one; `max_growth`: largest real part of the Jacobian's
    eigenvalues at the returned state (1/s; < 0 = linearly stable), computed only when a polish
    was attempted, else NaN; `linear_solver`: what factorised the steps' and the polish's matrices, resolved
    (`"lapack-band"`, `"lapack-band-callback"`, `"band-elimination"`, `"pardiso"`, `"superlu"`, `"dense"`), or
    `"none"` where nothing was factorised (an explicit solver without a polish); ROP scene files keep it as the
    root attribute `linear_solver`.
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
    linear_solver: str = eqx.field(static=True, default="none")


SOLVERS = ("rk4", "etdrk4", "rodas4", "rk4-diffrax", "tsit5", "dopri5", "kvaerno5")
# Lands on the fine-RK4 equilibrium on fig2a–d (‖ΔRa‖/‖Ra‖ ≤ 3e-14, tests/test_rop_fast.py, slow) and on the
# rtol-1e-6 one on the ROP hard cases (many peaks, D2 = 0.01, D2 = 100: ≤ 4e-12), as 1e-4 and 1e-5 do, in
# 36 % fewer steps than 1e-4 (benchmarks/README.md §1c).
RODAS4_RTOL = 1e-3
# Without the polish (`solve_rop_batch`, `polish=False`) the steps themselves must reach residual 1e-10: at
# rtol 1e-3 26 of 64 fig2a members stalled near 6e-11 until t_max; at 1e-4 all 64 converge.
RODAS4_RTOL_UNPOLISHED = 1e-4
# Where the integrator hands over to the Newton polish (`polish_tol=None`). RK4 and ETDRK4 hand over early: the
# slow tail is most of an explicit run (fig2a: t ≈ 1.7e3 → 8.1e3 for residual 1e-5 → 1e-8). Rodas4's L-stable steps
# cross that tail in a few large steps, and at 1e-5 the equilibrium is still outside Newton's quadratic basin on
# larger cells: from there the damped Newton took 18 / 15 iterations at 1,000 / 2,000 compartments (the full step
# overshoots along the slow mode ~10×), from 1e-6 3 / 3, for 3 / 2 more Rodas4 steps (same equilibria to
# ≤ 2e-14; benchmarks/README.md §1c).
POLISH_TOL = {"rk4": 1e-5, "etdrk4": 1e-5, "rodas4": 1e-6}
# Rodas4's step-size control (benchmarks/README.md §1c, "Fewer rejected steps"): an I controller of gain 0.7
# (diffrax's plain I controller has 1: on fig2a–d it rejected 14–26 of 60–97 step attempts in the pattern's fast
# transient), and a first step of `RODAS4_FIRST_STEP` times the fastest local reaction time at the start
# (`reaction_time_step`) instead of diffrax's heuristic, which reads the fast diffusion of the initial noise
# (≈ 45/s) as the time scale and starts at 0.01 s, five steps below what the L-stable method takes at once.
# Together 49 / 75 / 76 / 75 attempts (8–16 rejected) instead of 60 / 97 / 93 / 89 on fig2a–d, the same equilibria.
RODAS4_I_GAIN = 0.7
RODAS4_FIRST_STEP = 0.25


def _refuse_traced(where: str, **arguments):
    """A `ParameterError` when an argument holds a tracer: `where` runs on the host (adaptive steps whose count it
    reads, the handover to the polish, the stability check), so a caller's `jax.jit`, `grad` or `vmap` reached
    numpy deep inside with a raw `TracerArrayConversionError` (found by probing)."""
    for name, value in arguments.items():
        if any(isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(value)):
            raise ParameterError(
                f"{where}: parameter '{name}' is traced (inside jax.jit, grad or vmap), but {where} runs on the host "
                f"and cannot be traced: for gradients of an equilibrium use rop_steady_state_newton (implicit "
                f"gradients, jittable), for many parameter sets solve_rop_batch")


def _check_step_options(rtol, atol, dt, max_steps):
    """The adaptive-step options of `solve_rop` and `solve_rop_batch`, checked before anything is traced
    (`rtol=None`, `dt=None`: the solver's default)."""
    if rtol is not None:
        rtol = check_real("rtol", rtol, 0.0, 1.0, lo_open=True, hi_open=True)
    atol = check_real("atol", atol, 0.0)
    if dt is not None:
        dt = check_real("dt", dt, 0.0, lo_open=True)
    return rtol, atol, dt, check_int("max_steps", max_steps, 1)


# Steps per integration before a solve gives up (`max_steps`): a single solve's (RK4's steps are fixed, so it
# stops at `min(t_max, MAX_STEPS·dt)`) and a Rodas4 batch member's
MAX_STEPS = 2_000_000
MAX_STEPS_BATCH = 100_000

# The smallest step an adaptive solver may take (s) before the solve stops as stalled. Steps only collapse when a
# stage or the error estimate is not finite (an overflowing state): rejected again and again, 2e6 attempts took
# 90-160 s on 24 compartments before (found by probing). Far below any step of a solve that works: Rodas4 starts
# at a quarter of the fastest local reaction time (10.6 s on fig2a) and its smallest accepted steps are ~0.5 s.
DT_MIN = 1e-9


def rodas4_controller(rtol, atol) -> diffrax.PIDController:
    """Rodas4's step-size controller (`RODAS4_I_GAIN`), RMS norm; `rtol`, `atol` go in as arrays; stops below
    `DT_MIN`."""
    return diffrax.PIDController(rtol=jnp.asarray(rtol, dtype=float), atol=jnp.asarray(atol, dtype=float),
                                 pcoeff=0.0, icoeff=RODAS4_I_GAIN, dtmin=DT_MIN, force_dtmin=False)


def reaction_time_step(system: RopSystem, y) -> jax.Array:
    """`RODAS4_FIRST_STEP / ρ`, with ρ the largest spectral radius (1/s) of the local reaction blocks
    (`reaction_jacobian_blocks`) at `y`: the first step of an L-stable method, which treats diffusion implicitly,
    is limited by the reaction's own time scale (fig2a: ρ = 0.024/s, a first step of 10.6 s). Traced; a reaction
    without rates (ρ = 0) gives infinity, which the caller clips."""
    B = reaction_jacobian_blocks(system, y)
    tr, det = B[:, 0, 0] + B[:, 1, 1], B[:, 0, 0] * B[:, 1, 1] - B[:, 0, 1] * B[:, 1, 0]
    disc = 0.25 * tr**2 - det  # eigenvalues tr/2 ± √disc: real if disc ≥ 0, else a complex pair of modulus √det
    rho = jnp.max(jnp.where(disc >= 0, 0.5 * jnp.abs(tr) + jnp.sqrt(jnp.maximum(disc, 0.0)),
                            jnp.sqrt(jnp.maximum(det, 0.0))))
    return jnp.where(rho > 0, RODAS4_FIRST_STEP / jnp.where(rho > 0, rho, 1.0), jnp.inf)


def _stability_factor(linear) -> str:
    """How `max_growth(method="arnoldi")` factorises after steps that factorised with `linear`
    (`rop_linear_solver`): on the band LU where they did (a narrow band, on the host or in the program), SuperLU
    otherwise."""
    band = isinstance(linear, (BandedLU, HostBandLU)) or (isinstance(linear, SparseLU) and linear.solver == "banded")
    return "banded" if band else "superlu"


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
    rtol: float | None = None,
    atol: float = 1e-9,
    steady_tol: float = 1e-8,
    t_max: float = 2e5,
    y0=None,
    seed: int = 0,
    noise: float = 0.01,
    check_every: int = 200,
    max_steps: int = MAX_STEPS,
    throw: bool = False,
    polish: bool = True,
    polish_tol: float | None = None,
    polish_max_change: float = 0.05,
    boundary=None,
    linear_solver: str = "auto",
) -> RopSolution:
    """Integrate Eqs 2–3 from `y0` until steady state.

    **Main arguments:**

    - `mesh`: the `CellMesh`.
    - `auxin`: auxin field `(N,)` (e.g. `auxin_equilibrium(mesh, AuxinParams())`), a scalar, or a function
      `auxin(x, y)` of the compartment centroids (e.g. `lambda x, y: np.exp(-1.5 * x / mesh.length)`).
    - `params`: `RopParams`.
    - `solver`: `"rk4"` (paper's method: classical RK4, constant step, hand-written `while_loop`
      testing the steady state every `check_every` steps), `"etdrk4"` (exponential ETDRK4,
      `rhjax.rop.etdrk4`: diffusion exact in the eigenbasis of the mesh, reaction explicit, adaptive
      step with an embedded error estimate; on Fig 2A's cell it is limited by the reaction's own
      stiffness, ≈ 12/s at the patch, see benchmarks/README.md), `"rk4-diffrax"` (the same RK4 through
      diffrax with a steady-state `Event`), `"tsit5"`, `"dopri5"` (adaptive explicit, PID
      controller; at rtol 1e-6 tsit5 settles at the diffusion's stability edge on Fig 2A, where its residual
      stalls near 1e-7 though the state is the equilibrium to 1e-12: ask for `rtol=1e-8` to reach `steady_tol`
      1e-8), `"kvaerno5"` (adaptive implicit, stiff), `"rodas4"` (linearly implicit Rosenbrock,
      `rhjax.rop.rosenbrock.Rodas4`: L-stable, the exact Jacobian (`RopJacobianValues` on its pattern; dense
      `RopJacobian` with `linear_solver="dense"`) factorised once per step,
      no step limit; then the same polish, its stability check by Arnoldi, `max_growth(method="arnoldi")`;
      the fastest path to an equilibrium, benchmarks/README.md).

    **Other arguments:**

    - `dt`: RK4 step; default 0.8× the stability limit `2.785/λ` with λ from `rop_lambda_max` at
      `y0`; a larger step raises `StabilityError`. For adaptive solvers (`etdrk4` included): the
      initial step (default `2.785/λ`; `rodas4`: `reaction_time_step`, a quarter of the fastest local reaction time).
    - `rtol`, `atol`: adaptive step-size tolerances; `rtol=None`: `RODAS4_RTOL` (1e-3) for `rodas4`
      (`RODAS4_RTOL_UNPOLISHED`, 1e-4, with `polish=False`), else 1e-6 (`etdrk4`, `rodas4`: RMS norm; for
      `etdrk4` 1e-6 follows the RK4 trajectory into the same basin on every Fig 2 scene,
      tests/test_rop_fast.py; looser steps sit at the reaction's stability edge and the residual stalls).
    - `steady_tol`: equilibrium when the relative residual (module docstring) is ≤ this.
    - `t_max`: give up at this time; `max_steps`: give up after this many steps (every solver, per integration:
      RK4's steps are fixed, so it stops at `min(t_max, max_steps·dt)`), reported as not converged. Every
      argument here is traced (a new value compiles nothing) except `max_steps` for the diffrax solvers
      (`rodas4`, `etdrk4`, ...): diffrax sizes its loop by it, so a new value compiles that integration again;
      RK4's is traced.
    - `y0`: initial `(Ra, Ri)`; default `initial_state(mesh, auxin, params, seed=seed, noise=noise)`.
    - `throw`: raise `ConvergenceError` instead of returning `converged=False`.
    - `polish`, `polish_tol`, `polish_max_change`: the Newton polish of the module docstring (for
      `solver="rk4"`, `"etdrk4"` and `"rodas4"`; `polish=False` integrates to `steady_tol`); `polish_tol=None`:
      the solver's handover residual `POLISH_TOL` (1e-5 for `rk4` and `etdrk4`, 1e-6 for `rodas4`). No effect when
      `polish_tol ≤ steady_tol`.

    - `boundary`: `(N,)` weight of the outline loss `p` per compartment (`rop_system`; default
      `mesh.boundary`; `rhjax.mesh.cell.outline_sides` gives each side of the rectangle).
    - `linear_solver`: how `rodas4` factorises its steps and its polish (`rop_linear_solver`): `"auto"`
      (default: LAPACK's band LU called natively from the program while its band is narrow, `BAND_FLOPS_MAX`,
      the host sparse direct solver beyond), `"host-banded"`, `"banded"` (block elimination in the program),
      `"sparse"` or `"dense"`.

    **Returns:** a `RopSolution`. A state that turned non-finite raises `StabilityError`.
    """
    check_call("solve_rop", mesh=(mesh, CellMesh), params=(params, RopParams))
    _refuse_traced("solve_rop", auxin=auxin, params=params, y0=y0)
    check_choice("solver", solver, SOLVERS)
    check_choice("linear_solver", linear_solver, LINEAR_SOLVERS)
    # options the chosen solver has no use for are refused, not dropped (found by probing: rk4 with rtol=0.5 or
    # linear_solver="dense" gave the default's result); a bad value is named as such first (`_check_step_options`)
    if rtol is not None and solver in ("rk4", "rk4-diffrax"):
        _check_step_options(rtol, atol, dt, max_steps)
        raise ParameterError(f"parameter 'rtol': solver {solver!r} takes fixed steps (dt) and has no tolerance; "
                             f"rtol applies to the adaptive solvers")
    if linear_solver != "auto" and solver != "rodas4":
        raise ParameterError(f"parameter 'linear_solver' = {linear_solver!r}: only solver 'rodas4' factorises by it "
                             f"(solver {solver!r} polishes with a dense LU)")
    params.validate()
    steady_tol = check_real("steady_tol", steady_tol, 0.0, lo_open=True)
    t_max = check_real("t_max", t_max, 0.0, lo_open=True)
    check_every = check_int("check_every", check_every, 1)
    rtol, atol, dt, max_steps = _check_step_options(rtol, atol, dt, max_steps)
    check_bool("polish", polish), check_bool("throw", throw)  # "no" is truthy (found by probing)
    if not isinstance(mesh, CellMesh):
        raise ParameterError(f"parameter 'mesh': must be a rhjax.mesh.cell.CellMesh, got {type(mesh).__name__}")
    check_param_shapes(params, mesh.n, "solve_rop", "for several parameter sets, use solve_rop_batch", "params.")
    if solver == "etdrk4":  # its exact diffusion is the eigenbasis of one D·Δ per species
        for name in ("D1", "D2"):
            if np.ndim(getattr(params, name)) != 0:
                raise ParameterError(f"parameter 'params.{name}': a per-compartment diffusion rate has no common "
                                     f"eigenbasis, which etdrk4 integrates in; use solver='rodas4' or 'rk4'")
    if callable(auxin):  # its values are checked as an array's (a cast to float kept 1 of 1+1j and read bools as 0/1)
        auxin = auxin(mesh.centroids[:, 0], mesh.centroids[:, 1])
    auxin = check_array("auxin", auxin, (mesh.n,), 0.0, allow_scalar=True)
    if boundary is not None:
        boundary = boundary_weights(mesh, boundary)
    check_int("seed", seed, 0)
    check_real("noise", noise, 0.0)
    if y0 is not None:
        if not isinstance(y0, (tuple, list)) or len(y0) != 2:
            raise ParameterError(f"parameter 'y0': must be a pair (Ra, Ri) of ({mesh.n},) arrays")
        y0 = tuple(check_array(f"y0[{k}]", v, (mesh.n,), 0.0) for k, v in enumerate(y0))
    system = rop_system(mesh, auxin, params, boundary)
    if y0 is None:
        y0 = initial_state(mesh, system.auxin, params, seed=seed, noise=noise)
    y0 = tuple(jnp.asarray(u, dtype=float) for u in y0)
    _check_finite_rates(_rates_finite(system, y0)[None], "solve_rop")
    # the explicit step bound (a dense eigenvalue problem of the Laplacian): Rodas4 has no step limit
    lam = None if solver == "rodas4" else rop_lambda_max(system, y0)
    if rtol is None:
        rtol = (RODAS4_RTOL if polish else RODAS4_RTOL_UNPOLISHED) if solver == "rodas4" else 1e-6
    # a Partial (a pytree: static function, traced `system`) so that the jitted loops are compiled
    # once per mesh size, not once per call as a fresh closure would be
    f = jax.tree_util.Partial(_field_of_state, system)

    tic = time.perf_counter()
    polished, growth = False, float("nan")
    factorised = "dense" if solver == "kvaerno5" else "none"  # diffrax's implicit stages: lineax's dense LU
    if solver in ("rk4", "etdrk4", "rodas4"):
        # rodas4 factorises by `linear_solver` (its steps and its polish); rk4 and etdrk4 keep the dense polish
        linear = rop_linear_solver(system.lap, linear_solver) if solver == "rodas4" else None
        if solver == "rk4":
            dt = check_rk4_step(dt, lam, _ROP)
            # `max_steps` caps RK4's steps too, as it caps each diffrax integration: a huge auxin level makes
            # λ_max huge and the stable step tiny, and ⌈t_max / dt⌉ steps then never end (auxin 1e300 ran for hours)
            advance = lambda y, tol, t_left: (*rk4_until_steady(  # noqa: E731
                f, y, dt, tol, min(float(t_left), max_steps * float(dt)), check_every), False)  # fixed steps: no stall
        else:
            term, slv = _stiff_solver(system, solver, linear)
            if dt is not None:
                dt = check_real("dt", dt, 0.0, lo_open=True)
            elif solver == "etdrk4":
                dt = RK4_STABILITY / lam
            # RMS error norm (diffrax's default): the error is weighed over the whole field, not at its worst
            # compartment. Rodas4: an I controller (`rodas4_controller`; with diffrax's first step it took 20 % fewer
            # steps than the PID on fig2a)
            ctrl = (rodas4_controller(rtol, atol) if solver == "rodas4" else
                    diffrax.PIDController(rtol=jnp.asarray(rtol, dtype=float), atol=jnp.asarray(atol, dtype=float),
                                          pcoeff=0.3, icoeff=0.4, dtmin=DT_MIN, force_dtmin=False))
            advance = lambda y, tol, t_left: _integrate(term, slv, ctrl, system, y, dt, tol, t_left,  # noqa: E731
                                                        max_steps)
        polish_tol = check_real("polish_tol", POLISH_TOL[solver] if polish_tol is None else polish_tol, 0.0,
                                lo_open=True)
        polish_max_change = check_real("polish_max_change", polish_max_change, 0.0, lo_open=True)
        first_tol = max(polish_tol, steady_tol) if polish else steady_tol
        y, t, res, n, stalled = advance(y0, first_tol, t_max)
        factorised = linear.name if linear is not None else "none"
        if first_tol > steady_tol and float(res) <= first_tol:
            factorised = (linear or DenseLU()).name
            y_new, res_new = newton_polish(system, y, steady_tol, linear)
            change = float(jnp.max(jnp.abs(y_new[0] - y[0])) / jnp.max(jnp.abs(y[0])))
            if float(res_new) <= steady_tol and change <= polish_max_change:
                # Rodas4's whole path is ~0.1 s: a dense eigenvalue problem (0.4 s at N = 286) would dominate it
                growth = (max_growth(system, y_new, method="arnoldi",  # started along the polish's correction
                                     start=jnp.concatenate([y_new[0] - y[0], y_new[1] - y[1]]),
                                     factor=_stability_factor(linear))
                          if solver == "rodas4" else max_growth(system, y_new))
                polished = growth < 0
            if polished:
                y, res = y_new, res_new
            else:  # a saddle, a far jump or no convergence: keep stepping, as without the polish
                y, t2, res, n2, stalled = advance(y, steady_tol, t_max - float(t))
                t, n = t + t2, n + n2
    else:
        y, t, res, n, stalled = _solve_diffrax(system, y0, solver, dt, lam, rtol, atol, steady_tol, t_max, max_steps)
    y = tuple(jax.block_until_ready(u) for u in y)
    wall = time.perf_counter() - tic
    res = float(res)
    if bool(stalled):
        raise StabilityError(
            f"ROP solve stalled with solver {solver!r} at t = {float(t):g} s after {int(n)} accepted steps: its step "
            f"fell below {DT_MIN:g} s, every attempt rejected (a stage or the error estimate is not finite: the state "
            f"overflows; residual {res:.3g}). Check that the parameters and the initial state are in the model's range")
    if not (np.isfinite(res) and all(bool(jnp.all(jnp.isfinite(u))) for u in y)):
        limit = "" if lam is None else f"; RK4 limit at y0 is dt ≤ {RK4_STABILITY / lam:.4g}"
        raise StabilityError(
            f"ROP state became non-finite with solver {solver!r} (dt={dt}){limit} and the Jacobian grows as the "
            f"pattern sharpens: use a smaller dt (Rodas4: a smaller rtol)"
        )
    converged = res <= steady_tol
    why = ""
    if not converged and solver == "rk4":
        # RK4's step is fixed from the stability bound at y0, but the bound grows as the pattern sharpens (on 60
        # compartments from 9.6 to 24/s: the default step was twice the limit at the equilibrium, and RK4 ran
        # 862,000 bounded unstable steps to t_max at residual 0.95; found by probing). Said, not guessed at.
        lam_end = rop_lambda_max(system, y)
        if float(dt) * lam_end > RK4_STABILITY:
            why = (f"; RK4's step dt = {float(dt):.4g} is beyond the stability limit at the state reached "
                   f"(λ = {lam_end:.4g}: dt ≤ {RK4_STABILITY / lam_end:.4g}): the pattern sharpened after the step was "
                   f"chosen at y0, so RK4 is unstable there; pass a smaller dt, or use solver='rodas4' (no step limit)")
            if not throw:
                warnings.warn(f"solve_rop: not at steady state by t = {float(t):g} s (residual {res:.3g}){why}",
                              RuntimeWarning, stacklevel=2)
    if throw and not converged:
        # out of steps (diffrax counts rejected attempts too, `n` only the accepted ones): stopped short of t_max
        capped = "; max_steps reached" if float(t) < t_max * (1 - 1e-12) else ""
        raise ConvergenceError(
            f"ROP not at steady state by t={float(t):g} after {int(n)} steps (solver {solver}{capped}): residual "
            f"{res:.3g} > {steady_tol:g}{why}", iterations=int(n), residual=res,
        )
    return RopSolution(y[0], y[1], float(t), res, int(n), solver, bool(converged), wall, polished, growth,
                       factorised)


def newton_polish(system: RopSystem, y, steady_tol: float,
                  linear: BandedLU | HostBandLU | SparseLU | DenseLU | None = None):
    """Newton from `y` to `residual ≤ min(1e-13, steady_tol/100)`; returns `((Ra, Ri), residual)`.

    At most 25 iterations: from RK4's `polish_tol = 1e-5` it takes a handful on fig2a (quadratic convergence;
    15–18 damped ones on cells of 1,000–2,000 compartments, hence Rodas4's 1e-6), and a
    start outside the basin should fall back to RK4 quickly rather than grind through step halvings.
    `linear`: a `BandedLU`, `HostBandLU` or `SparseLU` of the Jacobian's pattern (`rop_linear_solver`) factorises the exact
    Jacobian values (`RopJacobianValues`) in `O(N β²)` or less; `None` or `DenseLU`: `jax.jacfwd` and a dense
    solve, `O(N³)`.
    """
    n = system.auxin.shape[0]
    z, res = _newton(system, jnp.concatenate([y[0], y[1]]), jnp.asarray(min(1e-13, steady_tol / 100)), 25, linear)
    return (z[:n], z[n:]), res


class SteadyState(eqx.Module):
    """diffrax `Event` condition: `max|f(y)| < tol · max|y|` (the module docstring's criterion), `f` the full
    right-hand side as the solver sees it (`solver.func`). `tol` is an array, so a new value compiles nothing
    (`diffrax.steady_state_event` builds a fresh closure per call, which `eqx.filter_jit` would recompile)."""

    tol: jax.Array

    def __call__(self, t, y, args, *, terms, solver, **kwargs):
        return max_abs(solver.func(terms, t, y, args)) < self.tol * max_abs(y)


@eqx.filter_jit  # one small program per mesh (op by op it would dispatch ~40 operations every solve)
def _rates_finite(system: RopSystem, y) -> jax.Array:
    """`(Ra's rates finite, Ri's rates finite)` at `y`, a `(2,)` bool array."""
    f = rop_vector_field(0.0, y, system)
    return jnp.stack([jnp.all(jnp.isfinite(f[0])), jnp.all(jnp.isfinite(f[1]))])


@eqx.filter_jit
def _members_rates_finite(base: RopSystem, params, auxin, y0) -> jax.Array:
    """`_rates_finite` of every batch member, `(B, 2)`."""
    return jax.vmap(lambda P, A, y: _rates_finite(RopSystem(base.lap, A, base.boundary, P), y))(params, auxin, y0)


def _check_finite_rates(finite, where: str):
    """`finite (B, 2)` (`_rates_finite` per member) all true, or `ParameterError`: an overflowing start (e.g.
    b = 1e300, r = 1e-300, a state of 1e300) left an adaptive solver rejecting step after step for 2e6 attempts
    (65-160 s on 24 compartments), then raised a misleading 'use a smaller rtol' (found by probing)."""
    finite = np.asarray(finite)
    if not finite.all():
        k, s = (int(i[0]) for i in np.nonzero(~finite))
        member = f" (member {k})" if finite.shape[0] > 1 else ""
        raise ParameterError(f"{where}{member}: the rates dRa/dt, dRi/dt at the initial state are not finite (they "
                             f"overflow in {'Ra' if s == 0 else 'Ri'}): the parameters, auxin, boundary loss or y0 "
                             f"are far outside the model's range")


def _solve_diffrax(system, y0, solver, dt, lam, rtol, atol, steady_tol, t_max, max_steps):
    term = diffrax.ODETerm(rop_vector_field)
    if solver == "rk4-diffrax":
        dt = check_rk4_step(dt, lam, _ROP)
        slv, ctrl = RK4(), diffrax.ConstantStepSize()
    else:
        slv = {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "kvaerno5": diffrax.Kvaerno5}[solver]()
        ctrl = diffrax.PIDController(rtol=jnp.asarray(rtol, dtype=float), atol=jnp.asarray(atol, dtype=float),
                                     pcoeff=0.3, icoeff=0.4, norm=max_abs, dtmin=DT_MIN, force_dtmin=False)
        dt = RK4_STABILITY / lam if dt is None else dt
    return _integrate(term, slv, ctrl, system, y0, dt, steady_tol, t_max, max_steps)


def _integrate(term, slv, ctrl, system, y0, dt, steady_tol, t_max, max_steps):
    """`diffeqsolve` from `y0` until the steady-state criterion `≤ steady_tol` (an `Event`) or `t_max`;
    `(y, t, residual, accepted steps, stalled)` (stalled: the step fell below `DT_MIN`). Every number goes in as
    an array: new values compile nothing."""
    event = diffrax.Event(SteadyState(jnp.asarray(steady_tol, dtype=float)))
    return _diffeqsolve(term, slv, ctrl, event, tuple(y0), system, None if dt is None else jnp.asarray(dt, dtype=float),
                        jnp.asarray(t_max, dtype=float), max_steps)


@eqx.filter_jit
def _diffeqsolve(term, slv, ctrl, event, y0, system, dt, t_max, max_steps):
    """`(y, t, residual, accepted steps, stalled)` of the end state, all in one program (the residual op by op cost 12 ms,
    an eighth of a 286-compartment Rodas4 solve). Rodas4 without `dt` starts at `reaction_time_step`."""
    if dt is None and isinstance(slv, Rodas4):  # not differentiated (its square roots have no derivative at 0)
        dt = jax.lax.stop_gradient(jnp.minimum(reaction_time_step(system, y0), t_max))
    sol = diffrax.diffeqsolve(
        term, slv, t0=0.0, t1=t_max, dt0=dt, y0=y0, args=system, saveat=diffrax.SaveAt(t1=True),
        stepsize_controller=ctrl, event=event, max_steps=max_steps, throw=False,
    )
    y = tuple(u[-1] for u in sol.ys)
    stalled = sol.result == diffrax.RESULTS.dt_min_reached  # the step collapsed (`DT_MIN`)
    return (y, sol.ts[-1], relative_residual(rop_vector_field(0.0, y, system), y), sol.stats["num_accepted_steps"],
            stalled)


def _stiff_solver(system: RopSystem, solver: str, linear=DenseLU()):
    """`(term, diffrax solver)` of a polished adaptive path. `"etdrk4"`: diffusion `(D1 Δ, D2 Δ)` exact in the
    eigenbasis of the mesh, the term the reaction alone. `"rodas4"`: the full field, its exact structured
    Jacobian (`RopJacobian`) factorised once per step."""
    if solver == "etdrk4":
        return diffrax.ODETerm(rop_reaction), ETDRK4(spectral_diffusion(system.lap), (system.params.D1,
                                                                                      system.params.D2))
    jac = RopJacobianValues() if isinstance(linear, (BandedLU, HostBandLU, SparseLU)) else RopJacobian(system.lap.to_dense())
    return diffrax.ODETerm(rop_vector_field), Rodas4(jac, linear)


LINEAR_SOLVERS = ("auto", "host-banded", "banded", "sparse", "dense")
# LAPACK's band LU factorises in `n·kl·(kl + ku)` flops after the RCM ordering (`band_flops`; β ∝ √N on a
# cell, so ∝ N²), the host sparse direct solver (PARDISO's nested dissection) in less as the band widens. Warm
# Rodas4 solves of fig2a-like cells, the two interleaved twice (2026-12-24, benchmarks/README.md §1c): the band LU
# 1.18× faster at 1,000 compartments (1.17e7 flops), PARDISO 1.17× faster at 1,250 (1.92e7), equal at 1,500
# (2.54e7), PARDISO 1.26× at 2,000 (4.26e7). The rule reads the band, not the compartment count: a long thin cell
# keeps a narrow band.
BAND_FLOPS_MAX = 1.5e7


def band_flops(lap: Laplacian) -> float:
    """`n·kl·(kl + ku)`: the flops of one band LU of the ROP Jacobian's pattern (`n = 2N` unknowns) in
    `BandFactorization`'s reverse Cuthill–McKee ordering (host, from the mesh's walls; `rop_linear_solver` compares
    it with `BAND_FLOPS_MAX`)."""
    return _band_layout(lap).flops


def _band_layout(lap: Laplacian):
    """The `BandLayout` of the ROP Jacobian's pattern (its diagonals included), made once per call that needs it."""
    from ..linalg.band import BandLayout  # noqa: PLC0415

    return BandLayout.from_pattern(*rop_jacobian_pattern(lap), 2 * lap.n)


def rop_linear_solver(lap: Laplacian, kind: str = "auto", min_block: int = 0, *, batch: bool = False):
    """How `Rodas4` (and the Newton polish) factorises `I/(hγ) − J` for the ROP system on a mesh.

    `"host-banded"`: `HostBandLU`, LAPACK's band LU (`gbtrf`/`gbtrs`) after a reverse Cuthill–McKee ordering,
    called from the program (`rhjax.linalg.band`: a native custom call on a CPU): one factorisation per step,
    its factors carried to the six stages as arrays. `"banded"`: `BandedLU`, block-tridiagonal elimination on
    the same ordering *inside* the program (differentiable, vmappable without host round trips, any device). `"sparse"`: `SparseLU`, the host
    sparse direct solver (`rhjax.linalg.sparse`: PARDISO where installed, else SuperLU). `"dense"`: `DenseLU`.
    `"auto"`: `"sparse"` when a band LU would cost more than `BAND_FLOPS_MAX` flops (`band_flops`: from about
    1,100 compartments on a fig2a-like cell); otherwise `"host-banded"` on a CPU, and `"banded"` on another
    device (where a host solve is a `pure_callback` round trip) or for a batch (`batch=True`) where the native
    band LU is missing (no numba: its `pure_callback` takes the GIL, so threads of members would queue)."""
    check_choice("linear_solver", kind, LINEAR_SOLVERS)
    layout = _band_layout(lap) if kind in ("auto", "host-banded") else None
    if kind == "auto":
        from ..linalg.band import native_available  # noqa: PLC0415

        if layout.flops > BAND_FLOPS_MAX:
            kind = "sparse"
        elif jax.default_backend() != "cpu" or (batch and not native_available()):
            kind = "banded"
        else:
            kind = "host-banded"
    if kind == "dense":
        return DenseLU()
    if kind == "host-banded":
        return HostBandLU.from_pattern(*rop_jacobian_pattern(lap), 2 * lap.n, layout=layout)
    if kind == "sparse":
        return SparseLU.from_pattern(*rop_jacobian_pattern(lap), 2 * lap.n)
    return BandedLU.from_pattern(*rop_jacobian_pattern(lap), 2 * lap.n, min_block)


def _flat_field(system: RopSystem):
    n = system.auxin.shape[0]

    def F(z):
        dRa, dRi = rop_vector_field(0.0, (z[:n], z[n:]), system)
        return jnp.concatenate([dRa, dRi])

    return F


def rop_steady_state_newton(mesh: CellMesh, auxin, params: RopParams, y0, *, tol: float = 1e-13,
                            max_iter: int = 50, check_traced: bool = True):
    """Polish an approximate equilibrium `y0 = (Ra, Ri)` by Newton's method on Eqs 2–3.

    Dense Jacobian (`jax.jacfwd`, 2N × 2N) and LU solve, with step halving while `‖F‖∞` does not
    decrease. Converges to the equilibrium whose basin `y0` is in, i.e. the same pattern a time
    stepper reached. Implemented with `jax.lax.custom_root`, so gradients w.r.t. `auxin` and
    `params` come from the implicit function theorem (one adjoint solve), not by unrolling.

    `check_traced`: traced parameters (a caller's `jit`, `vmap`, `grad`) are checked against their ranges when
    the program runs (`rhjax.spec.guard_params`); `False` for a program whose inputs were checked on the host
    (the coupled chain's): the check is a host callback, which keeps the program out of JAX's persistent
    compile cache.

    **Returns:** `(Ra, Ri)`; raises `ConvergenceError` if `max_i |dy_i/dt| > tol·max_i |y_i|`.
    """
    params = params.validate() if check_bool("check_traced", check_traced) else check_params(params)
    system = rop_system(mesh, auxin, params)
    z0 = jnp.concatenate([jnp.asarray(y0[0], dtype=float), jnp.asarray(y0[1], dtype=float)])
    z, res = _newton(system, z0, jnp.asarray(tol, dtype=float), max_iter)
    n = mesh.n
    if not isinstance(res, jax.core.Tracer) and not float(res) <= tol:
        raise ConvergenceError(f"Newton polish did not converge: relative residual {float(res):.3g} > {tol:g}",
                               iterations=max_iter, residual=float(res))
    return z[:n], z[n:]


@eqx.filter_jit
def _newton(system, z0, tol, max_iter, linear=None):
    F = _flat_field(system)
    n = system.auxin.shape[0]

    def newton_step(z, Fz):
        if linear is None or isinstance(linear, DenseLU):
            return dense.solve(jax.jacfwd(F)(z), -Fz)
        J = RopJacobianValues()(0.0, (z[:n], z[n:]), system)
        return linear.solve(linear.factor_shifted(J, 0.0), Fz)  # (0·I − J) dz = F

    def solve(F, z0):
        def step(c):
            z, k, _ = c
            Fz = F(z)
            dz = newton_step(z, Fz)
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
        return jnp.linalg.solve(jax.jacfwd(g)(y), y)  # transposed by custom_root: jnp.linalg.solve has the rule

    z = jax.lax.custom_root(F, z0, solve, tangent_solve)
    return z, jnp.max(jnp.abs(F(z))) / jnp.max(jnp.abs(z))


class RopBatch(eqx.Module):
    """Result of `solve_rop_batch`: a leading batch axis `B` on every field.

    `Ra`, `Ri` `(B, N)`; `t_equilibrium`, `residual` `(B,)`; `n_steps` `(B,)` accepted Rodas4 steps (RK4: the
    steps of the member's chunk, which runs until its last member is steady);
    `converged` `(B,)` bool (`residual ≤ steady_tol`); `max_growth` `(B,)` (NaN unless `stability=True`);
    `linear_solver`: what factorised Rodas4's steps, as `RopSolution.linear_solver` (`"none"` for RK4).
    """

    Ra: jax.Array
    Ri: jax.Array
    t_equilibrium: jax.Array
    residual: jax.Array
    n_steps: jax.Array
    converged: jax.Array
    max_growth: jax.Array
    linear_solver: str = eqx.field(static=True, default="none")


def _batched(x, b, shape):
    x = jnp.asarray(x, dtype=float)
    return jnp.broadcast_to(x, (b, *shape)) if x.ndim == len(shape) else x


@eqx.filter_jit
def _rodas4_core(base: RopSystem, linear, params: RopParams, auxin, y0, dt, rtol, atol, steady_tol, t_max,
                 max_steps):
    """The pure, vmappable Rodas4 solve: one member `(params, auxin (N,), y0)` to `residual ≤ steady_tol`."""
    system = RopSystem(base.lap, auxin, base.boundary, params)
    term, slv = _stiff_solver(system, "rodas4", linear)
    return _integrate(term, slv, rodas4_controller(rtol, atol), system, y0, dt, steady_tol, t_max, max_steps)


@eqx.filter_jit
def _rodas4_batch(base, linear, params, auxin, y0, dt, rtol, atol, steady_tol, t_max, max_steps):
    return jax.vmap(_rodas4_core, in_axes=(None, None, 0, 0, 0, None, None, None, None, None, None))(
        base, linear, params, auxin, y0, dt, rtol, atol, steady_tol, t_max, max_steps)


def _member_residuals(fy, y):
    """Each member's `relative_residual` of a batch-last state (fields `(N, B)`): `(B,)`."""
    return jax.vmap(relative_residual, in_axes=-1)(fy, y)


def _worst_member(fy, y):
    return jnp.max(_member_residuals(fy, y))


def _batch_last(base: RopSystem, params: RopParams, auxin) -> RopSystem:
    """The system of a whole batch with the batch as the *last* axis: fields `(N, B)`, parameters `(1, B)`, the
    outline weight `(N, 1)`; `rop_vector_field` broadcasts over it unchanged and each Laplacian gather moves a
    contiguous B-vector."""
    return RopSystem(base.lap, auxin.T, base.boundary[:, None], jax.tree_util.tree_map(lambda v: v[None, :], params))


@eqx.filter_jit
def _rk4_batch(base, params, auxin, y0, dt, steady_tol, t_max, check_every):
    system = _batch_last(base, params, auxin)
    f = jax.tree_util.Partial(_field_of_state, system)
    y, t, _, n = rk4_until_steady(f, (y0[0].T, y0[1].T), dt, steady_tol, t_max, check_every, _worst_member)
    return (y[0].T, y[1].T), t, _member_residuals(f(y), y), n


def solve_rop_batch(
    mesh: CellMesh,
    auxin,
    params: RopParams,
    *,
    y0=None,
    seeds=None,
    noise: float = 0.01,
    rtol: float = RODAS4_RTOL_UNPOLISHED,
    atol: float = 1e-9,
    steady_tol: float = 1e-10,
    t_max: float = 2e5,
    max_steps: int | None = None,
    stability: bool = False,
    chunk: int | None = None,
    threads: int | None = None,
    linear_solver: str = "auto",
    solver: str = "rodas4",
    dt: float | None = None,
    check_every: int = 200,
) -> RopBatch:
    """Solve Eqs 2–3 to equilibrium for a batch of parameter sets, auxin fields and initial states at once.

    A `jax.vmap` of the Rodas4 path (`solve_rop(solver="rodas4", polish=False)`: adaptive L-stable steps
    straight to `steady_tol`, which they reach as Newton-like steps); each member equals that single solve to
    round-off (tests/test_rop_batch.py). The batch runs as chunks of `chunk` members (the last one padded with
    copies of the first member, discarded), `threads` chunks at a time: a compiled XLA program runs on the
    thread that calls it and releases the GIL, so chunks in threads use every core, and a vmapped chunk takes
    as many steps as its slowest member, so smaller chunks waste fewer steps. One compile per mesh and chunk
    size.

    **Main arguments:**

    - `mesh`: the `CellMesh` (shared by the batch).
    - `auxin`: `(N,)` or a scalar (shared) or `(B, N)` (one field per member), or a function `auxin(x, y)` of
      the compartment centroids (shared).
    - `params`: `RopParams` whose fields are scalars (shared) or `(B,)` arrays (e.g. `RopParams(k2=ks)`); `B`
      is the longest leading axis among `params`, `auxin`, `y0` and `seeds`.

    **Other arguments:**

    - `y0`: `(Ra, Ri)`, each `(N,)` or `(B, N)`; default `initial_state` of each member (its parameters and
      auxin) with seed `seeds[k]` (default `0` for every member) and `noise`.
    - `rtol`, `atol`, `steady_tol`, `t_max`, `max_steps`: as in `solve_rop` (all traced but `max_steps`; its
      default is 100,000 per member for Rodas4 and `solve_rop`'s 2,000,000 for RK4, which stops at
      `min(t_max, max_steps·dt)`).
    - `stability`: compute every member's `max_growth(method="arnoldi")` on the host afterwards.
    - `chunk`: members per vmapped chunk (default `⌈B / threads⌉`, at most 4: on fig2a 16 members took 1.3 s in
      chunks of 4, 1.9 s in chunks of 2, 2.5 s in chunks of 8, two threads); `threads`: chunks run at once
      (default: the cores this process may use, `rhjax.resources.usable_cores`).
    - `linear_solver`: as in `solve_rop` (`rop_linear_solver`).
    - `solver`: `"rodas4"` (default: the vmapped chunks above) or `"rk4"`: the paper's method for the whole
      batch at once, with the batch as the *last* axis of every field (`(N, B)`: each wall's gather and scatter
      in the Laplacian moves a contiguous B-vector: 2.3× the compartment-steps/s of a `vmap` of single RK4
      loops at 64 members on fig2a, benchmarks/README.md §1c), one chunk per thread (`chunk` default
      `⌈B / threads⌉`), each until its every member's residual is `≤ steady_tol` or `t_max` (so `n_steps` is
      per chunk; no polish: for trajectories and the paper's path; `rtol`, `atol`, `linear_solver` unused). `dt`: the step (default 0.8× the stability limit of the stiffest member;
      beyond the limit `StabilityError`); `check_every`: steps between residual tests.

    **Returns:** a `RopBatch`.
    """
    check_call("solve_rop_batch", mesh=(mesh, CellMesh), params=(params, RopParams))
    _refuse_traced("solve_rop_batch", auxin=auxin, params=params, y0=y0)
    params.validate()
    check_choice("solver", solver, ("rodas4", "rk4"))
    check_choice("linear_solver", linear_solver, LINEAR_SOLVERS)
    steady_tol = check_real("steady_tol", steady_tol, 0.0)
    t_max = check_real("t_max", t_max, 0.0, lo_open=True)
    if max_steps is None:
        max_steps = MAX_STEPS if solver == "rk4" else MAX_STEPS_BATCH
    rtol, atol, dt, max_steps = _check_step_options(rtol, atol, dt, max_steps)
    check_real("noise", noise, 0.0)
    n = mesh.n
    if callable(auxin):  # as solve_rop takes it: a function of the compartment centroids (it was an "object dtype")
        auxin = auxin(mesh.centroids[:, 0], mesh.centroids[:, 1])
    # the same checks as solve_rop's, with an optional leading batch axis
    auxin = check_array("auxin", auxin, (None, n) if np.ndim(auxin) == 2 else (n,), 0.0, allow_scalar=True)
    if y0 is not None:
        if not isinstance(y0, (tuple, list)) or len(y0) != 2:
            raise ParameterError(f"parameter 'y0': must be a pair (Ra, Ri) of ({n},) or (B, {n}) arrays")
        y0 = tuple(check_array(f"y0[{k}]", v, (None, n) if np.ndim(v) == 2 else (n,), 0.0)
                   for k, v in enumerate(y0))
    for name in type(params).__dataclass_fields__:  # (2, N) ended in jax's "Cannot broadcast" (found by probing)
        if np.ndim(getattr(params, name)) > 1:
            raise ParameterError(f"parameter 'params.{name}' has shape {np.shape(getattr(params, name))}: "
                                 f"solve_rop_batch takes one value per member, shape (B,) (a 1-D field is the batch "
                                 f"axis, not one value per compartment); for per-compartment fields call solve_rop")
    leaves = [jnp.asarray(v) for v in jax.tree_util.tree_leaves(params)]
    sizes = [v.shape[0] for v in leaves if v.ndim == 1] + ([jnp.shape(auxin)[0]] if jnp.ndim(auxin) == 2 else [])
    if y0 is not None:
        sizes += [jnp.asarray(u).shape[0] for u in y0 if jnp.ndim(u) == 2]
    if seeds is not None:
        if np.ndim(seeds) != 1:  # one seed per member (len() of an int was a raw TypeError)
            raise ParameterError(f"parameter 'seeds' = {seeds!r}: must be a sequence of seeds, one per member")
        sizes.append(len(seeds))
    b = max(sizes, default=1)
    if any(s != b for s in sizes):
        raise ParameterError(f"solve_rop_batch: batch sizes disagree: {sorted(set(sizes))}")
    if b == 0:
        raise ParameterError("solve_rop_batch: the batch is empty (a leading axis of length 0)")
    P = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(jnp.asarray(v, dtype=float), (b,)), params)
    A = _batched(auxin, b, (n,)) if jnp.ndim(auxin) else jnp.full((b, n), float(auxin))
    # members are picked out on the host (numpy indexing: a jax gather per leaf and member cost 7 % of a
    # 64-member batch on fig2a); the programs take the numpy arrays as they would jax ones
    P_host, A_host = jax.tree_util.tree_map(np.asarray, P), np.asarray(A)
    if y0 is None:
        seeds = [0] * b if seeds is None else [check_int("seeds[k]", s, 0) for s in seeds]
        Pk = [jax.tree_util.tree_map(lambda v: v[k], P_host) for k in range(b)]
        ys = [initial_state(mesh, A_host[k], Pk[k], seed=seeds[k], noise=noise) for k in range(b)]
        y0 = tuple(np.stack([np.asarray(y[s]) for y in ys]) for s in range(2))
    else:
        y0 = tuple(np.asarray(_batched(u, b, (n,))) for u in y0)
    base = rop_system(mesh, jnp.ones(n), RopParams())
    # each member's start, as solve_rop checks its one (one program for the whole batch)
    _check_finite_rates(_members_rates_finite(base, P_host, A_host, tuple(map(np.asarray, y0))), "solve_rop_batch")
    num = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731  (arrays: new values compile nothing)
    threads = check_int("threads", threads, 1) if threads is not None else len(usable_cores())
    linear = None  # RK4: no linear solver (the stability check then factorises with SuperLU)
    if solver == "rk4":
        lam = rop_lambda_max(_batch_last(base, P, A), (y0[0].T, y0[1].T))
        dt = check_rk4_step(dt, lam, _ROP)
        every = check_int("check_every", check_every, 1)
        # one chunk per thread: a batch-last chunk gains from width (64 members ≈ 1.5× 16 per member, §1c)
        chunk = check_int("chunk", chunk, 1) if chunk is not None else -(-b // threads)

        def core(Pk, Ak, yk):
            # `max_steps` caps the batch's steps as it caps a single RK4 solve's (auxin 1e9: ~1e12 steps)
            y, t, res, n = _rk4_batch(base, Pk, Ak, yk, num(dt), num(steady_tol), num(min(t_max, max_steps * dt * (1 - 1e-12))),
                                      every)
            return (y, jnp.full(res.shape, t), res, jnp.full(res.shape, n, dtype=int),
                    jnp.zeros(res.shape, dtype=bool))  # fixed steps: no stall
    else:
        chunk = check_int("chunk", chunk, 1) if chunk is not None else min(4, -(-b // threads))
        linear = rop_linear_solver(base.lap, linear_solver, batch=True)
        if isinstance(linear, SparseLU):  # every member of every running chunk keeps its step's factorisation
            from ..linalg.sparse import POOL  # noqa: PLC0415

            POOL.reserve(threads * chunk)
        scalars = (num(rtol), num(atol), num(steady_tol), num(t_max))

        def core(Pk, Ak, yk):
            return _rodas4_batch(base, linear, Pk, Ak, yk, None, *scalars, max_steps)

    starts = list(range(0, b, chunk))

    def run(k0):  # members k0 … k0 + chunk − 1, padded with member k0 (a batch-last RK4 chunk runs to its
        ks = np.arange(k0, k0 + chunk)  # worst member: padding with another chunk's member would couple them)
        idx = np.where(ks < b, ks, k0)
        take = lambda v: v[idx]  # noqa: E731
        return core(jax.tree_util.tree_map(take, P_host), A_host[idx], tuple(map(take, y0)))

    if threads > 1 and len(starts) > 1:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            parts = list(pool.map(run, starts))
    else:
        parts = [run(k0) for k0 in starts]
    cat = lambda *xs: jnp.concatenate(xs)[:b]  # noqa: E731
    y, t, res, steps, stalled = jax.tree_util.tree_map(cat, *parts)
    bad = ~(jnp.isfinite(res) & jnp.all(jnp.isfinite(y[0]), axis=1) & jnp.all(jnp.isfinite(y[1]), axis=1)) | stalled
    if bool(jnp.any(bad)):
        fix = (f" at dt = {float(dt):.4g}: use a smaller dt" if solver == "rk4" else
               f" or stalled (a step below {DT_MIN:g} s, every attempt rejected: the state overflows); check the "
               f"parameters, or use a smaller rtol")
        raise StabilityError(f"solve_rop_batch ({solver}): the state of member(s) "
                             f"{np.flatnonzero(np.asarray(bad)).tolist()} became non-finite{fix}")
    growth = jnp.full((b,), jnp.nan)
    if stability:
        growth = jnp.asarray([max_growth(RopSystem(base.lap, A_host[k], base.boundary,
                                                   jax.tree_util.tree_map(lambda v: v[k], P_host)),
                                         (y[0][k], y[1][k]), method="arnoldi", factor=_stability_factor(linear))
                              for k in range(b)])
    return RopBatch(y[0], y[1], t, res, steps, res <= steady_tol, growth, "none" if linear is None else linear.name)
