"""The shell equilibrium: one damped Newton (`equilibrium`, jittable, implicit adjoint) and its host driver
`solve_shell` (checks, initial guess, load continuation, errors).

**The flat start.** A flat membrane has only bending (D-level) out-of-plane stiffness, so a plain Newton
step from the reference overshoots by orders of magnitude at the paper's load (p a⁴/(E t⁴) ≈ 320). The
solver therefore starts from a smooth *membrane guess* (`membrane_guess`): the shape of the Poisson solution
(−Δφ = 1, φ = 0 on the clamped outline, `ShellSystem.bump`) scaled to Hencky's centre deflection
`w0 ≈ 0.65 a (p a/(E t))^{1/3}` of an equivalent clamped disc (a = 2√φ_max). That state is stretched
everywhere, so its tangent is positive definite, and Newton converges quadratically from it.

**Newton** (`equilibrium`): one `lax.while_loop` whose body holds a single tangent assembly
(`residual_and_tangent`, skipped on the confirming iteration and on chord steps), a single sparse solve
(`rhjax.linalg.sparse.solve`: PARDISO or SuperLU on the host) and a backtracking line search on ‖r‖₂ (the
Newton direction is a descent direction of ½‖r‖² for any exact tangent, symmetric or not; the accepted
trial's residual is the next iteration's, so an iteration evaluates one residual per trial), Armijo
constant 1e-4, halving down to `min_step`. Once a step has contracted ‖r‖ by the factor `reuse_tangent`
(0.2), the next step is a *chord* step on the kept factorisation (one residual and one solve, no assembly
and no factorisation), as long as each contracts as well; a chord step that contracts less, or needs
damping, is followed by a new tangent (a failed line search is a failure only on a new tangent). Measured
on the paper's wall (h = 1): 3 tangents + 5 chord steps instead of 5 tangents on the fig3b (conservative)
path, 4 + 5 instead of 7 on the follower path, the same tolerance. Converged when ‖r‖₂ ≤ `rtol`·‖f_ext‖₂ +
`atol` (f_ext: the pressure force at the reference) or a new tangent's full step changes u by ≤
`xtol`·‖u‖∞ + 4ε‖X‖∞ (the round-off floor: the positions X + u are stored to ε‖X‖∞, and at the floor a Newton
step measured 0.7–0.8 ε‖X‖∞ on thin, thick (t = 20, 100 µm) and stiff (E = 1e8 MPa) walls alike, where the
residual's floor sat above rtol‖f_ext‖ and no relative step test could be met). Nothing raises inside `jit`: the
status is `EquilibriumInfo`.

**Implicit adjoint** (`jax.custom_vjp`): at the solution u*, with the tangent K = ∂r/∂u at u* (assembled by the
backward pass, unless the forward handed it over: `tangent_at_root` below), one transposed solve `Kᵀ λ = ū` and `(system, params)‾ = −(∂r/∂(system, params))ᵀ λ`
(one `jax.vjp` of the residual in the system's float leaves — the reference geometry — and the parameters).
The Newton iterations are never differentiated; `jacrev` of several outputs solves all adjoint right-hand
sides with one factorisation. A caller that maps its own parameters θ to `(system, params)` (the radius
morph of `rhjax.wall`) gets dθ by ordinary autodiff of that map. The tangent at u* is not factorised in
the forward pass (convergence is tested before a step is solved); the adjoint solves with it by iterative
refinement on the factorisation of the last tangent the Newton factorised, kept by `rhjax.linalg.sparse`
(it differs from K(u*) by the steps after it, each of which contracted ‖r‖ at least `reuse_tangent`-fold:
2-4 sweeps on the paper's wall), and factorises K(u*) only if that is gone or fails. `equilibrium` is the
two halves in one: `newton` (the root, not differentiated) and `implicit_equilibrium` (the adjoint at a root),
which a host helper may also call in two programs. With `newton(..., tangent_at_root=True)` the confirming
iteration assembles K(u*) as well (the same `cond` as every other assembly: no second copy of the element
tangent in the program) and hands it to `implicit_equilibrium(..., root_tangent=)`: then the gradient program
holds neither a Newton loop nor a tangent assembly, the two parts that dominate its compile.
`find_equilibrium` is `newton` compiled, the one Newton program per mesh for every host caller
(`solve_shell`, its continuation, the wall's host helpers).

**Load continuation** (`solve_shell`, host): if the solve from the guess fails (line search stalls, non-finite
values, too many iterations), geometric load levels from `continuation_start` to 1 follow, each level a
`find_equilibrium` call started from the previous solution, the step halved on failure; then
`ConvergenceError(iterations, residual)`.
"""

from __future__ import annotations

import dataclasses
import time
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ConvergenceError, ParameterError, check_bool, check_call, check_int, check_real
from ..linalg.sparse import check_dense_size, resolve_solver, solve
from .assembly import ShellParams, ShellSystem, energy, external_force_norm, positions, residual, residual_and_tangent
from .assembly import shell_params, shell_system
from .energy import ShellMaterial, validate_material
from .loads import PressureLoad

__all__ = ["EquilibriumInfo", "NewtonOptions", "NewtonTolerances", "ShellSolution", "check_solver_size", "continuation",
           "equilibrium", "find_equilibrium", "implicit_equilibrium", "membrane_guess", "newton", "solve_shell",
           "split_options"]


@dataclasses.dataclass(frozen=True)
class NewtonOptions:
    """Options of the shell Newton (hashable). In a program of the caller's, all are static (part of its key);
    `find_equilibrium`'s own program keys on `solver` only and takes the numbers as arrays (`NewtonTolerances`).

    - `rtol`, `atol`: converged when ‖r‖₂ ≤ rtol‖f_ext‖₂ + atol (µN). The default 1e-11 is near the
      round-off floor of the residual on the paper's meshes (≈ 1e-14 relative), so that the solution is exact
      to well below the 1e-5 finite-difference steps the gradient checks use (their error scales as
      rtol / step); the scenes pass their own `newton_rtol` (1e-9, ample for the figures).
    - `xtol`: also converged when a full Newton step changes u by ≤ xtol·‖u‖∞ + 4ε‖X‖∞ (X: the reference
      positions; the round-off floor of the residual sits above rtol‖f_ext‖ for tiny loads, thick or stiff
      walls, and a displacement below a few ulps of the positions cannot be resolved).
    - `max_iterations`: Newton steps per solve (per load level in the continuation).
    - `min_step`: smallest line-search step before a solve is declared failed.
    - `continuation_start`: first load level of the fallback continuation (fraction of the load).
    - `max_levels`: most load levels the fallback may use.
    - `initial_guess`: `"membrane"` (scaled Poisson bump, default) or `"flat"` (`solve_shell` only).
    - `verbose`: print one line per solve (`solve_shell`, host).
    - `solver`: direct solver, `"auto"` (PARDISO where importable, else SuperLU), `"pardiso"`, `"superlu"`
      (host, sparse), or `"dense"`: an LU in the program (`rhjax.linalg.sparse.solve`) — for small walls, an
      accelerator, or a program JAX's persistent cache can keep; the one that ran is `EquilibriumInfo.solver`.
    - `reuse_tangent`: keep the last factorised tangent for the next step while the residual contracted by
      at least this factor in the last step (a chord step: one residual and one solve on the kept factors
      instead of an assembly and a factorisation, ~1/10 of the cost); 0 gives plain Newton (a new tangent
      every step). The convergence test is the same either way. Batches (`vmap`) should pass 0: there a
      skipped assembly is still computed (a `cond` on a batched flag is a `select`), so a chord step saves
      only the factorisation and costs an extra iteration of every member.
    """

    rtol: float = 1e-11
    atol: float = 1e-13
    xtol: float = 1e-12
    max_iterations: int = 40
    min_step: float = 1.0 / 64
    continuation_start: float = 0.05
    max_levels: int = 64
    initial_guess: str = "membrane"
    verbose: bool = False
    solver: str = "auto"
    reuse_tangent: float = 0.2

    def __post_init__(self):
        check_real("rtol", self.rtol, 0.0, 1.0)
        check_real("atol", self.atol, 0.0)
        check_real("xtol", self.xtol, 0.0, 1.0)
        check_int("max_iterations", self.max_iterations, 1)
        check_real("min_step", self.min_step, 0.0, 1.0, lo_open=True)
        check_real("continuation_start", self.continuation_start, 0.0, 1.0, lo_open=True)
        check_int("max_levels", self.max_levels, 1)
        check_real("reuse_tangent", self.reuse_tangent, 0.0, 1.0, hi_open=True)
        check_bool("verbose", self.verbose)  # the word "no" is truthy: it printed
        if self.initial_guess not in ("membrane", "flat"):
            raise ParameterError("parameter 'initial_guess' must be 'membrane' or 'flat'")
        try:
            resolve_solver(self.solver)
        except ValueError as err:
            raise ParameterError(str(err)) from None


def check_solver_size(options: NewtonOptions, n_free: int) -> None:
    """Host, before tracing: a wall of `n_free` dofs fits `options.solver` (`check_dense_size` for `"dense"`)."""
    if options.solver == "dense":
        check_dense_size(n_free, what="walls", unit="free dofs")


class EquilibriumInfo(eqx.Module):
    """Status of one Newton solve (finite arrays, vmappable): `converged` (bool), `iterations` (accepted
    steps, chord steps included), `residual_norm` (‖r‖₂, µN), `tolerance` (the target rtol‖f_ext‖ + atol),
    `tangents` (tangents assembled and factorised: `iterations` minus the chord steps, plus retried steps);
    `solver` (static): the direct solver that ran (`"pardiso"`, `"superlu"` or `"dense"`); `tangent`: the CSR
    values of the last factorised tangent, set by the wall's host helpers (`rhjax.wall.solve`,
    `alignment_value`, `alignment_and_grad`, `alignment_field_gradients`) so that a nearby solve started from
    this solution can pass it as `tangent0` (its first step a chord step: `newton`); None elsewhere."""

    converged: jax.Array
    iterations: jax.Array
    residual_norm: jax.Array
    tolerance: jax.Array
    tangents: jax.Array
    solver: str = eqx.field(static=True, default="superlu")
    tangent: jax.Array | None = None


def membrane_guess(system: ShellSystem, params: ShellParams) -> jax.Array:
    """Membrane initial guess `(n_free,)` (module docstring) from the mean load, modulus and thickness
    (pure: works on host values and traced ones)."""
    pbar, Ebar, tbar = jnp.mean(params.p), jnp.mean(params.E), jnp.mean(params.thickness)
    a = system.bump_radius
    w0 = 0.65 * a * jnp.cbrt(jnp.abs(pbar) * a / (Ebar * tbar)) * jnp.sign(pbar)
    return w0 * system.bump


class NewtonTolerances(eqx.Module):
    """The numbers of `NewtonOptions` that the Newton loop reads — `rtol`, `atol`, `xtol`, `min_step`,
    `reuse_tangent`, `max_iterations` — as arrays: arguments of the compiled Newton, not part of its key, so a
    scene's `newton_rtol` (1e-9) and the wall model's 1e-11 run one program (`find_equilibrium`)."""

    rtol: jax.Array
    atol: jax.Array
    xtol: jax.Array
    min_step: jax.Array
    reuse_tangent: jax.Array
    max_iterations: jax.Array

    @staticmethod
    def of(options: NewtonOptions) -> "NewtonTolerances":
        f = lambda v: jnp.asarray(v, float)  # noqa: E731
        return NewtonTolerances(f(options.rtol), f(options.atol), f(options.xtol), f(options.min_step),
                                f(options.reuse_tangent), jnp.asarray(options.max_iterations, int))


def split_options(options: NewtonOptions) -> tuple[NewtonOptions, NewtonTolerances]:
    """`(static, numbers)`: the options a compiled Newton keys on — the solver that runs, `"auto"` resolved — and
    its numbers as arrays (`NewtonTolerances`), so that new tolerances or limits compile nothing
    (`find_equilibrium`, the wall scan's `ShellPoint`)."""
    return NewtonOptions(solver=resolve_solver(options.solver)), NewtonTolerances.of(options)


def _newton(system: ShellSystem, params: ShellParams, u0, opts: NewtonOptions, tangent_at_root, tangent0=None,
            tol: NewtonTolerances | None = None):
    """`(u, data of the last factorised tangent, data of K(u) if `tangent_at_root` else zeros, EquilibriumInfo)`
    (module docstring); `tangent0` as in `newton`. The loop reads its numbers from `tol` (default: `opts`'),
    and only the solver from `opts`."""
    tol = NewtonTolerances.of(opts) if tol is None else tol
    nrm = lambda v: jnp.sqrt(jnp.sum(v * v))  # noqa: E731
    ftol = tol.rtol * external_force_norm(system, params) + tol.atol
    # a few ulps of the positions X + u: no step below it can be resolved (the module docstring's floor)
    xfloor = 4.0 * jnp.finfo(u0.dtype).eps * jnp.max(jnp.abs(system.x_ref))
    symmetric = ~params.follower  # traced: both load paths are one program
    solver = resolve_solver(opts.solver)

    theta = tol.reuse_tangent

    # state: u, r(u), ‖r‖ at the iterate the last step started from, last factorised tangent data, the
    # tangent assembled in the last iteration, steps taken, done, converged, last step negligible, last LS
    # failed, next step needs a new tangent, tangents
    def body(s):
        u, r, rn_prev, data_f, _, it, _, _, small, ls_failed, refresh, n_tangents = s
        rn = nrm(r)
        finite = jnp.isfinite(rn)
        converged = finite & ((rn <= ftol) | small)
        stop = converged | ls_failed | ~finite | (it >= tol.max_iterations)
        # A chord step (`reuse_tangent`) while the last step contracted the residual well; otherwise a new
        # tangent. The confirming iteration assembles only the residual (the tangent costs ~20 residuals);
        # under `vmap` the cond is a select, and a stopped member is at least not factorised (`where`).
        # The kept tangent's factors are found by the solver's pool (same values: no factorisation).
        # `tangent_at_root`: the confirming iteration assembles K(u*) too (not factorised), for an adjoint in
        # another program, which then holds no tangent assembly of its own (the same cond: no second copy).
        keep = (theta > 0) & ~refresh & (rn <= theta * rn_prev)
        assemble = jnp.where(stop, tangent_at_root, ~keep)
        data = jax.lax.cond(assemble, lambda: residual_and_tangent(system, u, params)[1], lambda: data_f)
        du = -solve(system.pattern, data, r, symmetric=symmetric, where=~stop, solver=solver)
        du_ok = jnp.all(jnp.isfinite(du))
        du = jnp.where(du_ok, du, 0.0)

        def ls_cond(c):
            step, rt, _ = c
            ok = jnp.isfinite(rt) & (rt <= (1.0 - 1e-4 * step) * rn)
            return (~ok) & (step >= tol.min_step) & ~stop

        def ls_body(c):
            step = 0.5 * c[0]
            r_trial = residual(system, u + step * du, params)
            return step, nrm(r_trial), r_trial

        # the accepted trial's residual is the next iteration's: each iteration evaluates one residual per trial
        step, rt, r_trial = jax.lax.while_loop(ls_cond, ls_body, (jnp.asarray(2.0), jnp.asarray(jnp.inf), r))
        accepted = du_ok & jnp.isfinite(rt) & (rt <= (1.0 - 1e-4 * step) * rn) & ~stop
        umax = jnp.maximum(jnp.max(jnp.abs(u)), 1e-300)
        negligible = du_ok & (jnp.max(jnp.abs(du)) <= tol.xtol * umax + xfloor)
        un = jnp.where(accepted, u + step * du, u)
        rnext = jnp.where(accepted, r_trial, r)
        # a rejected but negligible step of an exact tangent is the round-off floor: converged; a chord step
        # that is rejected or damped is retried with a new tangent, never a failure
        conv = converged | (~stop & ~accepted & negligible & finite & ~keep)
        failed_ls = ~stop & ~accepted & ~negligible & ~keep
        new_small = accepted & (step == 1.0) & negligible & ~keep
        new_refresh = keep & ~(accepted & (step == 1.0))
        n_tangents = n_tangents + jnp.where(stop | keep, 0, 1)
        data_f = jnp.where(stop, data_f, data)  # what the stopping iteration assembled was not factorised
        return (un, rnext, rn, data_f, data, it + jnp.where(accepted, 1, 0), stop | conv, conv, new_small,
                failed_ls, new_refresh, n_tangents)

    f = jnp.asarray(False)
    zeros = jnp.zeros(system.pattern.nnz, u0.dtype)
    # a tangent factorised near u0 makes the first step a chord step on it (`rn_prev = inf`: `keep` holds);
    # all zeros (no tangent) makes it a Newton step
    kept = zeros if tangent0 is None else jnp.asarray(tangent0, u0.dtype)
    init = (u0, residual(system, u0, params), jnp.asarray(jnp.inf, u0.dtype), kept, zeros, jnp.asarray(0), f, f,
            f, f, ~jnp.any(kept != 0), jnp.asarray(0))
    u, _, rn, data_f, data_last, it, _, conv, _, _, _, n_tangents = jax.lax.while_loop(lambda s: ~s[6], body, init)
    info = EquilibriumInfo(converged=conv, iterations=it, residual_norm=jnp.where(jnp.isfinite(rn), rn, jnp.inf),
                           tolerance=ftol, tangents=n_tangents, solver=solver)
    return u, data_f, jnp.where(tangent_at_root, data_last, 0.0), info


def newton(system: ShellSystem, params: ShellParams, u0, options: NewtonOptions = NewtonOptions(), *,
           tangent_at_root=False, tangent0=None, restart=None, retry=True, tolerances=None):
    """The shell Newton itself, not differentiable: `(u*, EquilibriumInfo, tangent, root_tangent)`.

    `tangent` holds the CSR values of the last factorised tangent (what `implicit_equilibrium` refines the
    adjoint solve on); `root_tangent` the tangent K(u*) at the root, assembled by the confirming iteration
    when `tangent_at_root` (a traced bool: one program either way; costs one assembly), zeros otherwise.

    For a program that finds the equilibrium and a second one that differentiates at it (the wall's
    `alignment_and_grad`, the orientation fits' Jacobian): given both, the second holds neither a Newton loop
    nor a tangent assembly.

    `tangent0`: CSR values of a tangent factorised near `u0` — e.g. the `tangent` of the previous point of a
    scan, whose equilibrium is `u0` — so that the first step is a chord step on its kept factors (no assembly,
    no factorisation; a step that does not contract well takes a new tangent, as any chord step). All zeros
    or None (the default): the first step assembles. It changes the path and the counts in `EquilibriumInfo`,
    not the convergence test: where the equilibrium is unique (as on the wall's paper range) not the root either.

    `restart`: a second start (e.g. the membrane guess) for when the Newton from `u0` fails (and `retry`, a
    traced bool, holds): then it runs again from `restart`, without `tangent0`, in the same program (the Newton
    traced once), and the result and `EquilibriumInfo` are that run's.

    `tolerances`: a `NewtonTolerances` (arrays) used instead of `options`' numbers, whose `solver` alone then
    counts. Other arguments as `equilibrium`."""
    u0 = jnp.asarray(u0, float)
    if tangent0 is not None and jnp.shape(tangent0) != (system.pattern.nnz,):
        raise ParameterError(f"parameter 'tangent0': CSR values of the tangent, shape ({system.pattern.nnz},), "
                             f"got {jnp.shape(tangent0)}")
    at_root = jnp.asarray(tangent_at_root, bool)
    if restart is None:
        u, tangent, root_tangent, info = _newton(system, params, u0, options, at_root, tangent0, tolerances)
        return u, info, tangent, root_tangent
    restart = jnp.asarray(restart, float)
    zeros = jnp.zeros(system.pattern.nnz, u0.dtype)
    kept = zeros if tangent0 is None else jnp.asarray(tangent0, u0.dtype)

    def attempt(c):  # the first from u0 with tangent0, a second from `restart` with none
        first = c[0] == 0
        out = _newton(system, params, jnp.where(first, u0, restart), options, at_root, jnp.where(first, kept, 0.0),
                      tolerances)
        return (c[0] + 1,) + out

    def again(c):
        return (c[0] == 0) | ((c[0] == 1) & retry & ~c[4].converged)

    none = EquilibriumInfo(*(jnp.zeros((), t) for t in (bool, int, float, float, int)),
                           solver=resolve_solver(options.solver))
    _, u, tangent, root_tangent, info = jax.lax.while_loop(again, attempt, (0, u0, zeros, zeros, none))
    return u, info, tangent, root_tangent


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _at_root(options, system, params, u, tangent, root_tangent):
    return u


def _at_root_fwd(options, system, params, u, tangent, root_tangent):
    return u, (system, params, u, tangent, root_tangent)


def _zero_cotangent(x):
    return jnp.zeros_like(x) if jnp.issubdtype(x.dtype, jnp.inexact) else np.zeros(x.shape, jax.dtypes.float0)


def _at_root_bwd(options, res, u_bar):
    system, params, u, tangent, root_tangent = res
    # K(u*) is assembled here, for the adjoint only, unless the forward's confirming iteration assembled it
    # (`root_tangent`); it is never factorised when the forward's last factorised tangent is given: refine on
    # its factors, which differ from K(u*) by the well-contracting steps after it (`solve(near=)`).
    data = residual_and_tangent(system, u, params)[1] if root_tangent is None else root_tangent
    lam = solve(system.pattern, data, u_bar, transpose=True, symmetric=~params.follower,
                solver=resolve_solver(options.solver), near=tangent)
    diff, rest = eqx.partition((system, params), eqx.is_inexact_array)

    def r_of(d):
        sys_, par = eqx.combine(d, rest)
        return residual(sys_, u, par)

    _, vjp = jax.vjp(r_of, diff)
    (g,) = vjp(-lam)
    g = jax.tree.map(lambda gi, x: _zero_cotangent(x) if gi is None else gi, g, (system, params),
                     is_leaf=lambda v: v is None)
    # the root does not depend on where the Newton started, nor on the tangents its solves used: None (a
    # symbolic zero), not zeros — under a `jacrev` an array of zeros would be written for every row
    return g[0], g[1], None, None, None


_at_root.defvjp(_at_root_fwd, _at_root_bwd)


def implicit_equilibrium(system: ShellSystem, params: ShellParams, u, options: NewtonOptions = NewtonOptions(),
                         tangent=None, root_tangent=None):
    """`u`, an equilibrium of `system` under `params` found already (by `newton`, possibly in another compiled
    program), as a differentiable function of `(system, params)`: the implicit adjoint of `equilibrium`.

    **Main arguments:** `system`, `params` (as `equilibrium`); `u`: the converged free dofs (check
    `EquilibriumInfo.converged` first: the adjoint is the derivative of the root only at a root).

    **Other arguments:** `options` (`NewtonOptions`, static: the solver); `tangent`: `newton`'s last factorised
    tangent values, so that the adjoint solve refines on factors that are kept (default: it factorises K(u*));
    `root_tangent`: K(u*) from `newton(..., tangent_at_root=True)`, so that the adjoint assembles no tangent
    (default: it assembles K(u*); pass only the values `newton` returned for this very `u`).
    """
    return _at_root(options, system, params, jax.lax.stop_gradient(u), tangent, root_tangent)


def equilibrium(system: ShellSystem, params: ShellParams, u0, options: NewtonOptions = NewtonOptions()):
    """Static equilibrium `u*` of the wall `system` under `params`, as a differentiable function.

    The shape of optimistix's `root_find(residual, Newton, u0, args=(system, params), adjoint=ImplicitAdjoint())`:
    `newton` finds the root (not differentiated), `implicit_equilibrium` differentiates it.

    **Main arguments:**

    - `system`: `ShellSystem` (e.g. `shell_system(mesh)`, or one with a moved reference geometry).
    - `params`: `ShellParams` (scalars or per-element fields; `params.follower` picks the load path).
    - `u0`: starting displacement of the free dofs (`membrane_guess(system, params)` or a neighbouring
      solution); not differentiated.

    **Other arguments:**

    - `options`: `NewtonOptions` (static).

    **Returns:** `(u*, EquilibriumInfo)`; inside `jit` check `info.converged` (nothing raises there). The
    gradient is `−(∂r/∂(system, params))ᵀ K⁻ᵀ ū` with K the tangent at u* (module docstring).
    """
    found = jax.lax.stop_gradient((system, params, jnp.asarray(u0, float)))
    u, info, tangent, _ = newton(*found, options)
    return implicit_equilibrium(system, params, u, options, tangent), jax.tree_util.tree_map(jax.lax.stop_gradient, info)


@eqx.filter_jit
def _newton_program(system, params, u0, solver_options, tolerances, tangent_at_root, tangent0):
    return newton(system, params, u0, solver_options, tangent_at_root=tangent_at_root, tangent0=tangent0,
                  tolerances=tolerances)


def find_equilibrium(system: ShellSystem, params: ShellParams, u0, options: NewtonOptions = NewtonOptions(), *,
                     tangent_at_root=False, tangent0=None):
    """`newton` compiled, for host callers: one program per mesh (and direct solver) serves every caller and
    every value — `solve_shell` and its load continuation, the wall's `solve`, `alignment_value` and the forward
    half of `alignment_and_grad` (`tangent_at_root=True`: a traced flag, the same program; `tangent0` as in
    `newton`, always an array in the program, zeros when None: the same program again), whatever their
    tolerances and iteration limits (`NewtonTolerances`: arrays; a scene's `newton_rtol` is not another
    program). Returns as `newton`."""
    tangent0 = jnp.zeros(system.pattern.nnz) if tangent0 is None else jnp.asarray(tangent0, float)
    if tangent0.shape != (system.pattern.nnz,):  # before tracing: a clear error, not a shape error inside it
        raise ParameterError(f"parameter 'tangent0': CSR values of the tangent, shape ({system.pattern.nnz},), "
                             f"got {tangent0.shape}")
    return _newton_program(system, params, jnp.asarray(u0, float), *split_options(options),
                           jnp.asarray(tangent_at_root, bool), tangent0)


_energy_jit = eqx.filter_jit(energy)


def _scale_p(params: ShellParams, s: float) -> ShellParams:
    return eqx.tree_at(lambda q: q.p, params, params.p * s)


def continuation(system: ShellSystem, params: ShellParams, options: NewtonOptions = NewtonOptions()):
    """Host: load continuation from the reference over `equilibrium` (module docstring).

    Returns `(u, EquilibriumInfo, levels, iterations, tangents)`; raises `ConvergenceError` when it stalls.
    """
    u_prev, lam_prev, lam = jnp.zeros(system.n_free), 0.0, options.continuation_start
    levels = iterations = tangents = 0
    rn = float("inf")
    while True:
        levels += 1
        if levels > options.max_levels:
            raise ConvergenceError(f"shell Newton failed: load continuation stalled at level {lam_prev:.4g} "
                                   f"after {iterations} iterations (|r| = {rn:.3e})", iterations=iterations, residual=rn)
        pl = _scale_p(params, lam)
        guess = u_prev if lam_prev > 0 else membrane_guess(system, pl)
        u, info, *_ = find_equilibrium(system, pl, guess, options)
        iterations += int(info.iterations)
        tangents += int(info.tangents)
        rn = float(info.residual_norm)
        if options.verbose:
            print(f"  load level {lam:.4g}: {int(info.iterations)} Newton steps, |r| {rn:.3e}, "
                  f"converged {bool(info.converged)}")
        if bool(info.converged):
            if lam >= 1.0:
                return u, info, levels, iterations, tangents
            u_prev, lam_prev = u, lam
            lam = min(1.0, lam * 2.0)
        else:
            lam = lam_prev + 0.5 * (lam - lam_prev)
            if lam - lam_prev < 1e-4:
                raise ConvergenceError(f"shell Newton failed at load level {lam:.4g} after {iterations} iterations "
                                       f"(|r| = {rn:.3e} > tolerance {float(info.tolerance):.3e})",
                                       iterations=iterations, residual=rn)


class ShellSolution(eqx.Module):
    """Result of `solve_shell`.

    - `x (N, 3)`: deformed node positions; `u (n_free,)`: free-dof displacements.
    - `iterations`: accepted Newton steps (all load levels, chord steps included); `tangents`: tangents
      assembled and factorised; `load_steps`: load levels used (1 = direct).
    - `residual_norm`: final ‖r‖₂ (µN); `energy`: strain energy U (µN·µm).
    - `load_path`: `"conservative"` or `"follower"`; `timings`: seconds per phase (`setup`: checks, system,
      guess; `newton`: the `equilibrium` calls, the first call's compile included; `total`); `solver`: the
      sparse direct solver that ran (`EquilibriumInfo.solver`).
    """

    x: jnp.ndarray
    u: jnp.ndarray
    iterations: int = eqx.field(static=True)
    residual_norm: float = eqx.field(static=True)
    energy: float = eqx.field(static=True)
    load_steps: int = eqx.field(static=True)
    load_path: str = eqx.field(static=True)
    timings: tuple = eqx.field(static=True)
    solver: str = eqx.field(static=True, default="superlu")
    tangents: int = eqx.field(static=True, default=0)

    def timing(self, key: str) -> float:
        return dict(self.timings)[key]


def solve_shell(mesh, material: ShellMaterial, load: PressureLoad, *, options: NewtonOptions = NewtonOptions(),
                x0=None) -> ShellSolution:
    """Static equilibrium of the clamped wall `mesh` of `material` under the pressure `load` (host driver).

    **Main arguments:**

    - `mesh`: a `rhjax.mesh.wall.TriMesh` (outline clamped).
    - `material`: `ShellMaterial` (scalars or per-element fields).
    - `load`: `PressureLoad` from `rhjax.shell.pressure_load`; a scalar p takes the conservative path
      (energy U − pV, symmetric tangent), a per-element p the follower path (unsymmetric tangent).

    **Other arguments:**

    - `options`: `NewtonOptions`.
    - `x0`: initial deformed positions `(N, 3)` (e.g. a neighbouring solution in a scan); default: the
      membrane guess.

    Raises `ConvergenceError` when no load path converges, `ParameterError` on bad inputs.
    """
    from ..mesh.wall import TriMesh, check_mesh  # noqa: PLC0415

    check_call("solve_shell", mesh=(mesh, TriMesh), material=(material, ShellMaterial), load=(load, PressureLoad),
               options=(options, NewtonOptions))
    # a hand-built mesh gets the generators' checks: every node clamped failed in a raw reduction, none
    # clamped (free edges) only after a whole load continuation (found by probing)
    check_mesh(mesh)
    t_start = time.perf_counter()
    validate_material(material.E, material.nu, material.thickness)
    T = mesh.n_triangles
    for name, v in (("E", material.E), ("nu", material.nu), ("thickness", material.thickness), ("p", load.p)):
        if jnp.ndim(v) not in (0, 1) or (jnp.ndim(v) == 1 and v.shape[0] != T):
            raise ParameterError(f"parameter '{name}' must be a scalar or have shape ({T},), got {jnp.shape(v)}")
    if not np.all(np.isfinite(np.asarray(load.p))):
        raise ParameterError("parameter 'p' (the load's pressure, MPa): must be finite, in (-inf, inf)")
    if jnp.ndim(load.p) == 1 and not load.follower:
        raise ParameterError("a per-element pressure needs the follower path (PressureLoad.follower=True)")
    system = shell_system(mesh)
    check_solver_size(options, system.n_free)
    # Per-element E and p on both load paths: every wall scene on this mesh runs one compiled program.
    params = shell_params(material, load).as_fields(T)
    if x0 is not None:
        x0 = np.asarray(x0, float)
        if x0.shape != (mesh.n_nodes, 3) or not np.all(np.isfinite(x0)):
            raise ParameterError(f"x0 must be a finite ({mesh.n_nodes}, 3) array")
        u0 = jnp.asarray((x0 - np.asarray(system.x_ref)).ravel()[np.asarray(system.free)])
    elif options.initial_guess == "membrane":
        u0 = membrane_guess(system, params)
    else:
        u0 = jnp.zeros(system.n_free)
    t_newton = time.perf_counter()
    u, info, *_ = find_equilibrium(system, params, u0, options)
    iterations, levels, tangents = int(info.iterations), 1, int(info.tangents)
    if options.verbose:
        print(f"  shell Newton: {iterations} steps ({tangents} tangents), |r| {float(info.residual_norm):.3e}, "
              f"converged {bool(info.converged)}")
    if not bool(info.converged):
        u, info, levels, more, more_tangents = continuation(system, params, options)
        iterations, tangents = iterations + more, tangents + more_tangents
    t_done = time.perf_counter()
    return ShellSolution(
        x=positions(system, u), u=u, iterations=iterations, residual_norm=float(info.residual_norm),
        energy=float(_energy_jit(system, u, params)), load_steps=levels,
        load_path="follower" if bool(params.follower) else "conservative",
        timings=(("setup", t_newton - t_start), ("newton", t_done - t_newton), ("total", time.perf_counter() - t_start)),
        solver=info.solver, tangents=tangents,
    )
