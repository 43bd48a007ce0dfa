"""Newton solver for the shell equilibrium: `solve_shell`, the one entry point.

Each Newton step runs one jitted call (element residuals + 36 SoA jvps + `segment_sum` into the fixed
CSR pattern) and one host SuperLU factorisation. The loop itself is Python (host factorisation).

**The flat start.** A flat membrane has only bending (D-level) out-of-plane stiffness, so a plain Newton
step from the reference overshoots by orders of magnitude at the paper's load (p a⁴/(E t⁴) ≈ 320). The
solver therefore starts from a smooth *membrane guess*: the shape of the Poisson solution
(−Δφ = 1, φ = 0 on the clamped outline) scaled to Hencky's centre deflection
`w0 ≈ 0.65 a (p a/(E t))^{1/3}` of an equivalent clamped disc (a = 2√φ_max). That state is stretched
everywhere, so its tangent is positive definite, and Newton converges quadratically from it. If a
step still fails (line search stalls, non-finite values, too many iterations), the solver falls back
to load continuation: geometric load levels from `continuation_start` to 1, each level started from
the previous solution, with the step halved on failure.

**Line search.** Backtracking on ½‖r‖² (the Newton direction is a descent direction of it for any exact
tangent, symmetric or not), Armijo constant 1e-4, halving down to `min_step`.

**Convergence.** ‖r‖₂ ≤ `rtol`·‖f_ext‖₂ + `atol`, with f_ext the pressure force at the reference;
otherwise `ConvergenceError(iterations, residual)` is raised.
"""

from __future__ import annotations

import dataclasses
import time

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import ConvergenceError, ParameterError, check_int, check_real
from ..linalg.sparse import factorize
from .assembly import ShellParams, build_system, positions, shell_functions, shell_params
from .energy import ShellMaterial, validate_material
from .loads import PressureLoad

__all__ = ["NewtonOptions", "ShellSolution", "solve_shell", "get_system"]


@dataclasses.dataclass(frozen=True)
class NewtonOptions:
    """Options of `solve_shell`.

    - `rtol`, `atol`: residual tolerance ‖r‖ ≤ rtol‖f_ext‖ + atol (µN).
    - `xtol`: also converged when a full Newton step changes u by ≤ xtol·‖u‖∞ (the round-off floor of
      the residual can sit above rtol‖f_ext‖ for tiny loads).
    - `max_iterations`: Newton steps per load level.
    - `min_step`: smallest line-search step before a level is declared failed.
    - `continuation_start`: first load level of the fallback continuation (fraction of the load).
    - `max_levels`: most load levels the fallback may use.
    - `initial_guess`: `"membrane"` (scaled Poisson bump, default) or `"flat"`.
    - `verbose`: print one line per Newton step.
    """

    rtol: float = 1e-9
    atol: float = 1e-12
    xtol: float = 1e-11
    max_iterations: int = 40
    min_step: float = 1.0 / 64
    continuation_start: float = 0.05
    max_levels: int = 64
    initial_guess: str = "membrane"
    verbose: bool = False

    def __post_init__(self):
        check_real("rtol", self.rtol, 0.0, 1.0)
        check_real("atol", self.atol, 0.0)
        check_real("xtol", self.xtol, 0.0, 1.0)
        check_int("max_iterations", self.max_iterations, 1)
        check_real("min_step", self.min_step, 0.0, 1.0, lo_open=True)
        check_real("continuation_start", self.continuation_start, 0.0, 1.0, lo_open=True)
        check_int("max_levels", self.max_levels, 1)
        if self.initial_guess not in ("membrane", "flat"):
            raise ParameterError("parameter 'initial_guess' must be 'membrane' or 'flat'")


class ShellSolution(eqx.Module):
    """Result of `solve_shell`.

    - `x (N, 3)`: deformed node positions; `u (n_free,)`: free-dof displacements.
    - `iterations`: total Newton steps (all levels); `load_steps`: load levels used (1 = direct).
    - `residual_norm`: final ‖r‖₂ (µN); `energy`: strain energy U (µN·µm); `converged`: True.
    - `load_path`: `"conservative"` or `"follower"`; `timings`: seconds per phase (`assembly` = jitted
      residual + tangent incl. the first call's compile, `compile`, `factorisation`, `line_search`, `total`).
    """

    x: jnp.ndarray
    u: jnp.ndarray
    iterations: int = eqx.field(static=True)
    residual_norm: float = eqx.field(static=True)
    energy: float = eqx.field(static=True)
    converged: bool = eqx.field(static=True)
    load_steps: int = eqx.field(static=True)
    load_path: str = eqx.field(static=True)
    timings: tuple = eqx.field(static=True)

    def timing(self, key: str) -> float:
        return dict(self.timings)[key]


_SYSTEMS: dict = {}


def get_system(mesh, follower: bool):
    """Cached `(ShellSystem, ShellFunctions)` of a mesh and load path (built once per mesh object)."""
    key = (id(mesh), bool(follower))
    hit = _SYSTEMS.get(key)
    if hit is None or hit[0].mesh is not mesh:
        system = build_system(mesh, follower=follower)
        hit = (system, shell_functions(system))
        if len(_SYSTEMS) > 16:
            _SYSTEMS.clear()
        _SYSTEMS[key] = hit
    return hit


def membrane_bump(mesh) -> tuple[np.ndarray, float]:
    """Shape of a clamped membrane bulge: the P1 Poisson solution −Δφ = 1, φ = 0 on the clamp.

    Returns `(phi / max phi (N,), a_eq)` with `a_eq = 2 sqrt(max φ)` the radius of the disc of equal
    peak (for a disc of radius a, max φ = a²/4). Used to start Newton near the pressurised membrane.
    """
    X, tri = mesh.nodes, mesh.triangles
    p = X[tri]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    area = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    # P1 Laplacian (cotangent form via gradients of barycentric functions).
    g = np.stack([p[:, 2] - p[:, 1], p[:, 0] - p[:, 2], p[:, 1] - p[:, 0]], axis=1)  # edge opposite each vertex
    ke = np.einsum("tid,tjd->tij", g, g) / (4 * area)[:, None, None]
    n = mesh.n_nodes
    L = sp.csr_matrix((ke.ravel(), (np.repeat(tri, 3, axis=1).ravel(), np.tile(tri, (1, 3)).ravel())), shape=(n, n))
    m = np.zeros(n)
    np.add.at(m, tri.ravel(), np.repeat(area / 3, 3))
    fr = ~mesh.fixed
    phi = np.zeros(n)
    phi[fr] = spla.spsolve(L[fr][:, fr].tocsc(), m[fr])
    return phi / phi.max(), 2.0 * np.sqrt(max(phi.max(), 1e-30))


def _membrane_guess(system, params: ShellParams) -> np.ndarray:
    shape, a = membrane_bump(system.mesh)
    pbar = float(np.mean(np.asarray(params.p)))
    Ebar = float(np.mean(np.asarray(params.E)))
    tbar = float(np.mean(np.asarray(params.thickness)))
    w0 = 0.65 * a * np.cbrt(abs(pbar) * a / (Ebar * tbar)) * np.sign(pbar)
    d = np.zeros_like(system.x_ref)
    d[:, 2] = w0 * shape
    return d.ravel()[system.free]


def _scale_p(params: ShellParams, s: float) -> ShellParams:
    return eqx.tree_at(lambda q: q.p, params, params.p * s)


def _newton_level(fns, system, u, params, opts, ftol, stats):
    """Newton at one load level from `u`; returns (u, ‖r‖, converged)."""

    def assemble(u):
        t0 = time.perf_counter()
        r, data = fns.residual_and_tangent(jnp.asarray(u), params)
        r, data = np.asarray(r), np.asarray(data)
        stats["assembly"] += time.perf_counter() - t0
        return r, data, float(np.linalg.norm(r))

    def negligible(du, u):
        return np.max(np.abs(du)) <= opts.xtol * max(np.max(np.abs(u)), 1e-300)

    r, data, rn = assemble(u)
    for _ in range(opts.max_iterations):
        if not np.isfinite(rn):
            return u, rn, False
        if rn <= ftol:
            return u, rn, True
        t0 = time.perf_counter()
        try:
            lu = factorize(data, system.pattern, symmetric_values=not system.follower)
            du = -lu.solve(r)
        except RuntimeError:  # singular factor
            return u, rn, False
        stats["factorisation"] += time.perf_counter() - t0
        stats["iterations"] += 1
        if not np.all(np.isfinite(du)):
            return u, rn, False
        t0 = time.perf_counter()
        step, accepted = 1.0, False
        while step >= opts.min_step:
            un = u + step * du
            rt = np.asarray(fns.residual(jnp.asarray(un), params))
            rtn = float(np.linalg.norm(rt))
            if np.isfinite(rtn) and rtn <= (1.0 - 1e-4 * step) * rn:
                accepted = True
                break
            step *= 0.5
        stats["line_search"] += time.perf_counter() - t0
        if opts.verbose:
            print(f"  newton {stats['iterations']:3d}  |r| {rn:.3e} -> {rtn:.3e}  step {step:.3g}")
        if not accepted:
            # At the round-off floor the residual cannot decrease; a negligible step means converged.
            return u, rn, bool(negligible(du, u))
        u = un
        small_step = step == 1.0 and negligible(du, u)
        r, data, rn = assemble(u)
        if small_step and np.isfinite(rn):
            return u, rn, True
    return u, rn, bool(rn <= ftol)


def solve_shell(mesh, material: ShellMaterial, load: PressureLoad, *, options: NewtonOptions = NewtonOptions(), x0=None) -> ShellSolution:
    """Static equilibrium of the clamped wall `mesh` of `material` under the pressure `load`.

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
    t_start = time.perf_counter()
    validate_material(material.E, material.nu, material.thickness)
    T = mesh.n_triangles
    for name, v in (("E", material.E), ("nu", material.nu), ("thickness", material.thickness), ("p", load.p)):
        if jnp.ndim(v) not in (0, 1) or (jnp.ndim(v) == 1 and v.shape[0] != T):
            raise ParameterError(f"parameter '{name}' must be a scalar or have shape ({T},), got {jnp.shape(v)}")
    if not np.all(np.isfinite(np.asarray(load.p))):
        raise ParameterError("pressure must be finite")
    if jnp.ndim(load.p) == 1 and not load.follower:
        raise ParameterError("a per-element pressure needs the follower path (PressureLoad.follower=True)")
    system, fns = get_system(mesh, load.follower)
    params = shell_params(material, load)
    stats = {"assembly": 0.0, "factorisation": 0.0, "line_search": 0.0, "iterations": 0}

    u_ref = np.zeros(system.n_free)
    f_ext = np.asarray(fns.residual(jnp.asarray(u_ref), _scale_p(params, 1.0))) - np.asarray(
        fns.residual(jnp.asarray(u_ref), _scale_p(params, 0.0))
    )
    ftol_full = opts_tol = options.rtol * float(np.linalg.norm(f_ext)) + options.atol
    del opts_tol
    if x0 is not None:
        x0 = np.asarray(x0, float)
        if x0.shape != (mesh.n_nodes, 3) or not np.all(np.isfinite(x0)):
            raise ParameterError(f"x0 must be a finite ({mesh.n_nodes}, 3) array")
        u0 = (x0 - system.x_ref).ravel()[system.free]
    elif options.initial_guess == "membrane":
        u0 = _membrane_guess(system, params)
    else:
        u0 = u_ref.copy()

    u, rn, ok = _newton_level(fns, system, u0, params, options, ftol_full, stats)
    levels = 1
    if not ok:
        # Load continuation from the reference: geometric levels, step halved on failure.
        u_prev, lam_prev = u_ref.copy(), 0.0
        lam = options.continuation_start
        levels = 0
        while True:
            levels += 1
            if levels > options.max_levels:
                raise ConvergenceError(
                    f"shell Newton failed: load continuation stalled at level {lam_prev:.4g} "
                    f"after {stats['iterations']} iterations (|r| = {rn:.3e})",
                    iterations=stats["iterations"], residual=rn,
                )
            pl = _scale_p(params, lam)
            guess = u_prev if lam_prev > 0 else _membrane_guess(system, pl)
            u, rn, ok = _newton_level(fns, system, guess, pl, options, options.rtol * lam * np.linalg.norm(f_ext) + options.atol, stats)
            if ok:
                if lam >= 1.0:
                    break
                u_prev, lam_prev = u, lam
                lam = min(1.0, lam * 2.0 if lam_prev > 0 else lam)
            else:
                lam = lam_prev + 0.5 * (lam - lam_prev)
                if lam - lam_prev < 1e-4:
                    raise ConvergenceError(
                        f"shell Newton failed at load level {lam:.4g} (|r| = {rn:.3e})",
                        iterations=stats["iterations"], residual=rn,
                    )
    U = float(fns.energy(jnp.asarray(u), params))
    x = positions(system, jnp.asarray(u))
    total = time.perf_counter() - t_start
    timings = (
        ("assembly", stats["assembly"]),
        ("factorisation", stats["factorisation"]),
        ("line_search", stats["line_search"]),
        ("total", total),
    )
    return ShellSolution(
        x=x, u=jnp.asarray(u), iterations=stats["iterations"], residual_norm=rn, energy=U, converged=True,
        load_steps=levels, load_path="follower" if system.follower else "conservative", timings=timings,
    )
