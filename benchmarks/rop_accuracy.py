"""ROP equilibrium (paper Eqs 2–3, Fig 2A gradient auxin): accuracy vs time, side by side with peers.

    python benchmarks/rop_accuracy.py [--quick] [--out DIR]

The ROP equilibrium is a steady state, so the error of a run is measured at the state it returns:
`err = ‖Ra − Ra_ref‖∞ / ‖Ra_ref‖∞`, with `Ra_ref` the tightest RK4 run polished by
`rop_steady_state_newton` to a relative residual of 1e-13 (the time steppers converge to the same
pattern; a run that lands elsewhere shows an O(1) error).

Runs, all in one process on one machine (ratios are the reportable quantities):

- rhjax `solve_rop`: fixed-step RK4 over a dt sweep up to (and one step past) the stability limit
  `2.785/λ` (λ = `rop_lambda_max` at y0), RK4 over a `steady_tol` sweep (at a steady state, the
  stopping tolerance, not dt, sets the error), `rk4-diffrax`, adaptive explicit `tsit5`/`dopri5`
  over rtols, implicit `kvaerno5`; RK4 to a loose tolerance + Newton polish.
- peers: `scipy.integrate.solve_ivp` LSODA, BDF (analytic Jacobian: dense for LSODA, sparse for
  BDF) and RK45 on a numpy/scipy.sparse implementation of the same equations and the same
  Laplacian (`laplacian(mesh).to_scipy()`), stopped by a terminal event on the same residual; a
  numba RK4 loop (CSR Laplacian) as the per-step floor, also run to the same steady state.
- per-step cost of rhjax's RK4 vs numba (fixed step count), batched throughput (`jax.vmap` over
  64 values of k2 of a `fori_loop` of `rhjax.rop.rk4_step`), compile times separately.

Full mode: the default 286-compartment cell, several minutes. Quick mode (< 60 s): a 64-compartment
cell (pattern sharper there, so the default step is 0.4× the limit), a few points, short caps.
Writes `results/rop_accuracy[_quick].json` and `.png`.
"""

from __future__ import annotations

import time

import _common
from _common import CompileTimer, Results, fmt_table, log, parse_args, timeit

import diffrax  # noqa: F401,E402  (version recorded; used through rhjax)
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.integrate  # noqa: E402
import scipy.sparse  # noqa: E402

from rhjax.rop import AuxinParams, auxin_equilibrium  # noqa: E402
from rhjax.mesh.cell import cell_mesh  # noqa: E402
from rhjax.rop import (RK4_STABILITY, RopParams, initial_state, rk4_step, rop_lambda_max,  # noqa: E402
                       rop_steady_state_newton, rop_system, rop_vector_field, solve_rop)

import inspect  # noqa: E402

HAS_POLISH = "polish" in inspect.signature(solve_rop).parameters
PLAIN = {"polish": False} if HAS_POLISH else {}  # plain RK4 to steady_tol (sweeps)

PNAMES = ("D1", "a", "r", "p", "k1", "k2", "c", "D2", "b", "e")


def config(quick: bool) -> dict:
    if quick:
        return dict(n=64, dt_default_frac=0.4, dt_fracs=[0.4, 1.05], steady_default=1e-6,
                    steady_tols=[1e-5], steady_ref=1e-8, t_max=2e4, adaptive_rtols=[1e-6], adaptive_solvers=["tsit5"],
                    kv_rtols=[], adaptive_max_steps=40_000, kv_max_steps=200,
                    scipy_grid=[("LSODA", 1e-6, 1e-6), ("BDF", 1e-6, 1e-6)],
                    rk45=[(1e-6, 1e-6)], scipy_budget=5.0, step_n=2_000, batch=64, batch_steps=200,
                    repeats=3, hybrid_tol=1e-4)
    return dict(n=286, dt_default_frac=None, dt_fracs=[0.5, 0.8, 1.05], steady_default=1e-8,
                steady_tols=[1e-6, 1e-10], steady_ref=1e-10, t_max=2e5,
                adaptive_rtols=[1e-6], adaptive_solvers=["tsit5", "dopri5"], kv_rtols=[1e-6],
                adaptive_max_steps=150_000, kv_max_steps=1_000,
                scipy_grid=[("LSODA", 1e-4, 1e-8), ("LSODA", 1e-6, 1e-8), ("LSODA", 1e-8, 1e-8),
                            ("LSODA", 1e-6, 1e-6), ("LSODA", 1e-8, 1e-10), ("BDF", 1e-4, 1e-8),
                            ("BDF", 1e-6, 1e-8), ("BDF", 1e-8, 1e-8), ("BDF", 1e-8, 1e-10)],
                rk45=[(1e-6, 1e-8)], scipy_budget=60.0, step_n=20_000, batch=64, batch_steps=2_000,
                repeats=5, hybrid_tol=1e-5)


# ---------------------------------------------------------------- peers: numpy/scipy and numba
def numpy_model(mesh, auxin, params):
    """Eqs 2–3 with scipy.sparse: returns (rhs(t, z), jac_sparse(t, z), residual(z))."""
    L = scipy.sparse.csr_matrix(_lap(mesh).to_scipy())
    n = mesh.n
    A = np.asarray(auxin, dtype=float)
    bnd = np.asarray(mesh.boundary, dtype=float)
    P = {k: float(getattr(params, k)) for k in PNAMES}

    def rhs(t, z):
        Ra, Ri = z[:n], z[n:]
        act = Ri * (P["k1"] + P["k2"] * Ra**2 * A)
        dRa = P["D1"] * (L @ Ra) + P["a"] + act - P["c"] * Ra - (P["r"] + P["p"] * bnd) * Ra
        dRi = P["D2"] * (L @ Ri) + P["b"] - P["e"] * Ri - act + P["c"] * Ra
        return np.concatenate([dRa, dRi])

    def jac(t, z):
        Ra, Ri = z[:n], z[n:]
        g = P["k1"] + P["k2"] * Ra**2 * A
        dact = 2 * P["k2"] * Ra * A * Ri
        d = scipy.sparse.diags
        return scipy.sparse.bmat([[P["D1"] * L + d(dact - P["c"] - P["r"] - P["p"] * bnd), d(g)],
                                  [d(P["c"] - dact), P["D2"] * L - d(g + P["e"])]], format="csc")

    def residual(z):
        return np.max(np.abs(rhs(0.0, z))) / np.max(np.abs(z))

    return rhs, jac, residual, L


def banded_model(mesh, model):
    """`model` (from `numpy_model`) in a banded ordering, for LSODA's banded Jacobian: compartments in reverse
    Cuthill–McKee order, Ra and Ri of each compartment side by side, so the Jacobian's half-bandwidth is
    2β + 1 (β the RCM bandwidth of the Laplacian). Returns `(rhs, jac_packed, residual, band)` with
    `band = (lband, uband, order)`: state `w = z[order]`, `jac_packed[uband + i − j, j] = J[i, j]`."""
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    rhs, jac, residual, L = model
    n = mesh.n
    rcm = np.asarray(reverse_cuthill_mckee(scipy.sparse.csr_matrix(L), symmetric_mode=True))
    order = np.empty(2 * n, dtype=int)
    order[0::2], order[1::2] = rcm, rcm + n
    inverse = np.empty_like(order)
    inverse[order] = np.arange(2 * n)
    J0 = jac(0.0, np.ones(2 * n)).tocoo()
    half = int(np.abs(inverse[J0.row] - inverse[J0.col]).max())

    def rhs_b(t, w):
        return rhs(t, _unpermute(w, order))[order]

    def jac_b(t, w):
        J = jac(t, _unpermute(w, order)).tocoo()
        i, j = inverse[J.row], inverse[J.col]
        packed = np.zeros((2 * half + 1, 2 * n))
        np.add.at(packed, (half + i - j, j), J.data)
        return packed

    def residual_b(w):
        return residual(_unpermute(w, order))

    return rhs_b, jac_b, residual_b, (half, half, order)


def _lap(mesh):
    from rhjax.rop.transport import laplacian

    return laplacian(mesh)


class EllLaplacian(eqx.Module):
    """Benchmark-local alternative to `rhjax.rop.transport.Laplacian`: padded neighbour lists (ELL).

    `(Δu)_i = Σ_k w_ik (u[nbr_ik] − u_i)` with a gather instead of the edge list's two
    `segment_sum` scatters (XLA's CPU scatter is a serial loop, and is slower still under `vmap`).
    Same operator (`to_scipy()` entries); padding points at `i` itself with weight 0.
    """

    nbr: jax.Array
    w: jax.Array

    @classmethod
    def from_mesh(cls, mesh):
        L = scipy.sparse.csr_matrix(_lap(mesh).to_scipy())
        L.setdiag(0.0)
        L.eliminate_zeros()
        K = int(np.diff(L.indptr).max())
        nbr = np.repeat(np.arange(L.shape[0])[:, None], K, axis=1)
        w = np.zeros((L.shape[0], K))
        for i in range(L.shape[0]):
            sl = slice(L.indptr[i], L.indptr[i + 1])
            m = sl.stop - sl.start
            nbr[i, :m], w[i, :m] = L.indices[sl], L.data[sl]
        return cls(jnp.asarray(nbr), jnp.asarray(w))

    def apply(self, u):
        return jnp.sum(self.w * (u[self.nbr] - u[:, None]), axis=1)


class _Timeout(Exception):
    pass


def run_scipy(method, rtol, steady_tol, t_max, budget, model, z0):
    rhs, jac, residual, _ = model
    deadline = time.perf_counter() + budget
    nfev = [0]

    def fun(t, z):
        nfev[0] += 1
        if time.perf_counter() > deadline:
            raise _Timeout
        return rhs(t, z)

    def event(t, z):
        return residual(z) - steady_tol

    event.terminal, event.direction = True, -1
    kw, order = {}, None
    if method == "LSODA-banded":  # `model` from `banded_model`: its last entry is (lband, uband, order)
        lband, uband, order = model[3]
        kw = dict(jac=jac, lband=lband, uband=uband)
        method, z0 = "LSODA", np.asarray(z0)[order]
    elif method == "LSODA":
        kw["jac"] = lambda t, z: jac(t, z).toarray()
    elif method in ("BDF", "Radau"):
        kw["jac"] = jac
    tic = time.perf_counter()
    try:
        sol = scipy.integrate.solve_ivp(fun, (0.0, t_max), z0, method=method, rtol=rtol, atol=rtol * 1e-3,
                                        events=event, **kw)
    except _Timeout:
        return dict(wall_s=time.perf_counter() - tic, converged=False, status="timeout", nfev=nfev[0], z=None)
    wall = time.perf_counter() - tic
    z = sol.y[:, -1]
    res = float(residual(z))
    if order is not None:  # back to the (Ra, Ri) order of `numpy_model`
        z = _unpermute(z, order)
    # a terminal event is root-found to residual == steady_tol (up to the root tolerance)
    return dict(wall_s=wall, converged=bool(sol.status == 1 or res <= steady_tol), status=int(sol.status), nfev=nfev[0],
                n_steps=int(sol.t.size - 1), t_equilibrium=float(sol.t[-1]), residual=res,
                njev=int(getattr(sol, "njev", 0) or 0), nlu=int(getattr(sol, "nlu", 0) or 0), z=z)


def newton_finish(model, z, tol=1e-13, max_iter=25):
    """What a modeller adds to a scipy run that stopped near the equilibrium: Newton with the sparse Jacobian
    (`scipy.sparse.linalg.spsolve`, SuperLU) until `residual ≤ tol`. `model` from `numpy_model`. Returns
    `(z, iterations, converged)`."""
    import scipy.sparse.linalg

    rhs, jac, residual = model[:3]
    for k in range(max_iter):
        if residual(z) <= tol:
            return z, k, True
        z = z - scipy.sparse.linalg.spsolve(jac(0.0, z).tocsc(), rhs(0.0, z))
        if not np.all(np.isfinite(z)):
            return z, k + 1, False
    return z, max_iter, bool(residual(z) <= tol)


def _unpermute(w, order):
    z = np.empty_like(w)
    z[order] = w
    return z


def numba_model(mesh, auxin, params):
    import numba

    L = scipy.sparse.csr_matrix(_lap(mesh).to_scipy())
    L.sort_indices()
    indptr, indices, data = L.indptr.astype(np.int64), L.indices.astype(np.int64), L.data.astype(float)
    A = np.asarray(auxin, dtype=float)
    bnd = np.asarray(mesh.boundary, dtype=float)
    P = np.array([float(getattr(params, k)) for k in PNAMES])

    @numba.njit(cache=False, fastmath=False)
    def f(Ra, Ri, oa, oi, indptr, indices, data, A, bnd, P):
        D1, a, r, p, k1, k2, c, D2, b, e = P[0], P[1], P[2], P[3], P[4], P[5], P[6], P[7], P[8], P[9]
        for i in range(Ra.size):
            la = 0.0
            li = 0.0
            for k in range(indptr[i], indptr[i + 1]):
                j = indices[k]
                la += data[k] * Ra[j]
                li += data[k] * Ri[j]
            act = Ri[i] * (k1 + k2 * Ra[i] * Ra[i] * A[i])
            oa[i] = D1 * la + a + act - c * Ra[i] - (r + p * bnd[i]) * Ra[i]
            oi[i] = D2 * li + b - e * Ri[i] - act + c * Ra[i]

    @numba.njit(cache=False)
    def steps(Ra, Ri, nsteps, dt, indptr, indices, data, A, bnd, P):
        n = Ra.size
        k1a, k1i, k2a, k2i = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        k3a, k3i, k4a, k4i = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        ta, ti = np.empty(n), np.empty(n)
        for _ in range(nsteps):
            f(Ra, Ri, k1a, k1i, indptr, indices, data, A, bnd, P)
            for i in range(n):
                ta[i] = Ra[i] + 0.5 * dt * k1a[i]
                ti[i] = Ri[i] + 0.5 * dt * k1i[i]
            f(ta, ti, k2a, k2i, indptr, indices, data, A, bnd, P)
            for i in range(n):
                ta[i] = Ra[i] + 0.5 * dt * k2a[i]
                ti[i] = Ri[i] + 0.5 * dt * k2i[i]
            f(ta, ti, k3a, k3i, indptr, indices, data, A, bnd, P)
            for i in range(n):
                ta[i] = Ra[i] + dt * k3a[i]
                ti[i] = Ri[i] + dt * k3i[i]
            f(ta, ti, k4a, k4i, indptr, indices, data, A, bnd, P)
            for i in range(n):
                Ra[i] += dt / 6.0 * (k1a[i] + 2.0 * k2a[i] + 2.0 * k3a[i] + k4a[i])
                Ri[i] += dt / 6.0 * (k1i[i] + 2.0 * k2i[i] + 2.0 * k3i[i] + k4i[i])

    @numba.njit(cache=False)
    def resid(Ra, Ri, indptr, indices, data, A, bnd, P):
        oa, oi = np.empty(Ra.size), np.empty(Ra.size)
        f(Ra, Ri, oa, oi, indptr, indices, data, A, bnd, P)
        num = max(np.max(np.abs(oa)), np.max(np.abs(oi)))
        den = max(np.max(np.abs(Ra)), np.max(np.abs(Ri)))
        return num / den

    @numba.njit(cache=False)
    def steady(Ra, Ri, dt, tol, t_max, check_every, indptr, indices, data, A, bnd, P):
        n_done = 0
        res = resid(Ra, Ri, indptr, indices, data, A, bnd, P)
        while res > tol and n_done * dt < t_max:
            steps(Ra, Ri, check_every, dt, indptr, indices, data, A, bnd, P)
            n_done += check_every
            res = resid(Ra, Ri, indptr, indices, data, A, bnd, P)
        return n_done, res

    csr = (indptr, indices, data, A, bnd, P)

    def run_steps(y0, nsteps, dt):
        Ra, Ri = np.array(y0[0], dtype=float), np.array(y0[1], dtype=float)
        steps(Ra, Ri, nsteps, dt, *csr)
        return Ra, Ri

    def run_steady(y0, dt, tol, t_max, check_every=200):
        Ra, Ri = np.array(y0[0], dtype=float), np.array(y0[1], dtype=float)
        n, res = steady(Ra, Ri, dt, tol, t_max, check_every, *csr)
        return Ra, Ri, int(n), float(res)

    return run_steps, run_steady


# ---------------------------------------------------------------- main
def main():
    args = parse_args(__doc__.splitlines()[0])
    R = Results("rop_accuracy", quick=args.quick, out=args.out)
    C = config(args.quick)
    R["config"] = C
    mesh = cell_mesh(n_compartments=C["n"])
    auxin = auxin_equilibrium(mesh, AuxinParams())
    params = RopParams()
    system = rop_system(mesh, auxin, params)
    y0 = initial_state(mesh, auxin, params)
    lam0 = rop_lambda_max(system, y0)
    dt_lim = RK4_STABILITY / lam0
    dt_def = None if C["dt_default_frac"] is None else C["dt_default_frac"] * dt_lim
    dt_def_val = 0.8 * dt_lim if dt_def is None else dt_def
    R["problem"] = dict(n_compartments=mesh.n, states=2 * mesh.n, lambda_max_y0=lam0, dt_limit=dt_lim,
                        dt_default=dt_def_val, auxin_min=float(auxin.min()), auxin_max=float(auxin.max()),
                        lap_lambda_max=_lap(mesh).lambda_max())
    log(f"mesh {mesh.n} compartments, dt limit {dt_lim:.4g}, default dt {dt_def_val:.4g}, "
        f"load {R['machine']['loadavg']}")
    runs: list[dict] = []
    states: dict[int, tuple] = {}

    def record(row, y=None):
        row["id"] = len(runs)
        runs.append(row)
        if y is not None:
            states[row["id"]] = (np.asarray(y[0]), np.asarray(y[1]))
        log("  ", {k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in row.items()})
        return row

    compile_s = {}

    def rhjax_run(label, solver, **kw):
        tic = time.perf_counter()
        try:
            with CompileTimer() as ct:
                s = solve_rop(mesh, auxin, params, solver=solver, t_max=C["t_max"], **kw)
                jax.block_until_ready(s.Ra)
        except Exception as exc:  # noqa: BLE001  (a refused / exploded run is a result)
            return record(dict(family="rhjax " + solver, label=label, solver=solver, status=type(exc).__name__,
                               message=str(exc)[:200], wall_s=time.perf_counter() - tic, converged=False, **kw))
        wall = time.perf_counter() - tic
        compile_s.setdefault("solve_rop " + solver, []).append(ct.compile_s)
        return record(dict(family="rhjax " + solver, label=label, solver=solver, status="ok",
                           wall_s=wall, run_s=max(wall - ct.compile_s, 1e-6), compile_s=ct.compile_s,
                           solve_rop_wall_time=s.wall_time, n_steps=s.n_steps, t_equilibrium=s.t_equilibrium,
                           residual=s.residual, converged=s.converged, polished=bool(getattr(s, "polished", False)),
                           **kw), (s.Ra, s.Ri))

    log("rhjax RK4: dt sweep")
    for fr in C["dt_fracs"]:
        dt = fr * dt_lim
        rhjax_run(f"dt={fr:g}·limit", "rk4", dt=dt, steady_tol=C["steady_default"], **PLAIN)
    default_id = None
    for r in runs:
        if r["solver"] == "rk4" and abs(r["dt"] / dt_def_val - 1) < 1e-9:
            default_id = r["id"]
    if default_id is None:
        default_id = rhjax_run("default", "rk4", dt=dt_def, steady_tol=C["steady_default"], **PLAIN)["id"]
    runs[default_id]["label"] += " (default)"
    log("rhjax RK4: steady_tol sweep")
    for tol in C["steady_tols"]:
        rhjax_run(f"steady_tol={tol:g}", "rk4", dt=dt_def, steady_tol=tol, **PLAIN)
    if C["steady_ref"] not in C["steady_tols"] and C["steady_ref"] != C["steady_default"]:
        rhjax_run(f"steady_tol={C['steady_ref']:g}", "rk4", dt=dt_def, steady_tol=C["steady_ref"], **PLAIN)
    log("rhjax rk4-diffrax")
    rhjax_run("rk4-diffrax default", "rk4-diffrax", dt=dt_def, steady_tol=C["steady_default"])
    log("rhjax adaptive")
    for slv in C["adaptive_solvers"]:
        for rt in C["adaptive_rtols"]:
            rhjax_run(f"{slv} rtol={rt:g}", slv, rtol=rt, atol=rt * 1e-3, steady_tol=C["steady_default"],
                      max_steps=C["adaptive_max_steps"])
    for rt in C["kv_rtols"]:
        rhjax_run(f"kvaerno5 rtol={rt:g}", "kvaerno5", rtol=rt, atol=rt * 1e-3, steady_tol=C["steady_default"],
                  max_steps=C["kv_max_steps"])

    # --- reference: the tightest converged RK4 state, Newton-polished
    log("reference")
    cand = [r for r in runs if r["solver"] == "rk4" and r["converged"]]
    tight = min(cand, key=lambda r: r["steady_tol"])
    yt = states[tight["id"]]
    ref_tol = 1e-13
    newton = {}
    for k in range(2):
        tic = time.perf_counter()
        try:
            Ra_ref, Ri_ref = rop_steady_state_newton(mesh, auxin, params, yt, tol=ref_tol)
        except Exception:  # noqa: BLE001
            ref_tol = 1e-12
            Ra_ref, Ri_ref = rop_steady_state_newton(mesh, auxin, params, yt, tol=ref_tol)
        jax.block_until_ready(Ra_ref)
        newton[f"call{k + 1}_s"] = time.perf_counter() - tic
    Ra_ref, Ri_ref = np.asarray(Ra_ref), np.asarray(Ri_ref)
    ref_res = float(np.max(np.abs(np.concatenate([np.asarray(u) for u in rop_vector_field(
        0.0, (jnp.asarray(Ra_ref), jnp.asarray(Ri_ref)), system)]))) / max(np.abs(Ra_ref).max(),
                                                                             np.abs(Ri_ref).max()))
    R["reference"] = dict(from_run=tight["label"], newton_tol=ref_tol, residual=ref_res,
                          Ra_max=float(Ra_ref.max()), Ra_min=float(Ra_ref.min()), newton_timing=newton)
    compile_s["newton_polish"] = dict(first_call_s=newton["call1_s"], second_call_s=newton["call2_s"])

    def err(Ra):
        return float(np.max(np.abs(np.asarray(Ra) - Ra_ref)) / np.max(np.abs(Ra_ref)))

    # --- hybrid: RK4 to a loose tolerance, then Newton
    log("hybrid RK4 + Newton")
    scene_id = default_id
    if HAS_POLISH:  # solve_rop's own default: RK4 to polish_tol, then Newton (the scenes' setting)
        for tol in sorted({C["steady_default"], 1e-10}, reverse=True):
            r = rhjax_run(f"rk4 + Newton polish, steady_tol={tol:g}" + (" (default)" if tol == C["steady_default"]
                                                                         else ""), "rk4", dt=dt_def, steady_tol=tol)
            r["family"] = "rhjax rk4+polish (solve_rop)"
            if tol == C["steady_default"]:
                scene_id = r["id"]
        runs[default_id]["label"] = runs[default_id]["label"].replace(" (default)", " (default dt, no polish)")
    h = rhjax_run(f"rk4 steady_tol={C['hybrid_tol']:g} + Newton 1e-12", "rk4", dt=dt_def,
                  steady_tol=C["hybrid_tol"], **PLAIN)
    if h["status"] == "ok":
        for k in range(2):  # first call compiles for this input; the second is the run cost
            tic = time.perf_counter()
            try:
                yh = rop_steady_state_newton(mesh, auxin, params, states[h["id"]], tol=1e-12)
                jax.block_until_ready(yh)
                ok = True
            except Exception:  # noqa: BLE001
                yh, ok = states[h["id"]], False
            tn = time.perf_counter() - tic
        h.update(family="rhjax rk4+newton (manual)", newton_s=tn, run_s=h["run_s"] + tn, wall_s=h["wall_s"] + tn,
                 converged=ok, residual=1e-12 if ok else h["residual"])
        states[h["id"]] = (np.asarray(yh[0]), np.asarray(yh[1]))

    # --- the fast path (issue 13): Rodas4 + polish + Arnoldi check (the scenes' default), and Rodas4 alone
    log("rhjax rodas4")
    for label, kw in [("rodas4 + polish (scenes' default)", {}),
                      ("rodas4 + polish (scenes' default), second call", {}),
                      ("rodas4 rtol 1e-4 to 1e-10, no polish", dict(rtol=1e-4, polish=False, steady_tol=1e-10))]:
        r = rhjax_run(label, "rodas4", **kw)
        r["family"] = "rhjax rodas4"

    # --- peers: scipy
    log("scipy solve_ivp")
    model = numpy_model(mesh, auxin, params)
    z0 = np.concatenate([np.asarray(y0[0]), np.asarray(y0[1])])
    f_j = np.concatenate([np.asarray(u) for u in rop_vector_field(0.0, y0, system)])
    R["problem"]["numpy_vs_jax_rhs_maxdiff"] = float(np.max(np.abs(model[0](0.0, z0) - f_j)))
    for method, rt, tol in C["scipy_grid"] + [("RK45", rt, tol) for rt, tol in C["rk45"]]:
        o = run_scipy(method, rt, tol, C["t_max"], C["scipy_budget"], model, z0)
        z = o.pop("z")
        row = dict(family="scipy " + method, label=f"{method} rtol={rt:g} steady_tol={tol:g}", solver=method,
                   rtol=rt, steady_tol=tol, run_s=o["wall_s"], **o)
        record(row, None if z is None else (z[:mesh.n], z[mesh.n:]))

    # --- peers: numba RK4 to the same steady state
    log("numba RK4")
    tic = time.perf_counter()
    nb_steps, nb_steady = numba_model(mesh, auxin, params)
    nb_steps(y0, 2, dt_def_val)
    nb_steady(y0, dt_def_val, 1.0, 1.0)
    compile_s["numba"] = dict(first_call_s=time.perf_counter() - tic)
    for fr, tol in [(None, C["steady_default"])] + [(None, t) for t in C["steady_tols"]] + \
            [(fr, C["steady_default"]) for fr in C["dt_fracs"] if fr <= 1.0 and fr * dt_lim != dt_def_val]:
        dt = dt_def_val if fr is None else fr * dt_lim
        tic = time.perf_counter()
        Ra, Ri, n, res = nb_steady(y0, dt, tol, C["t_max"])
        w = time.perf_counter() - tic
        ok = bool(np.isfinite(res) and res <= tol)
        record(dict(family="numba rk4", label=f"numba dt={dt / dt_lim:.3g}·limit steady_tol={tol:g}",
                    solver="numba-rk4", dt=dt, steady_tol=tol, run_s=w, wall_s=w, n_steps=n, residual=res,
                    t_equilibrium=n * dt, converged=ok, status="ok" if np.isfinite(res) else "nonfinite"),
               (Ra, Ri) if np.isfinite(res) else None)

    for r in runs:
        if r["id"] in states:
            r["error"] = err(states[r["id"]][0])

    # --- per-step cost: fixed step count, same dt: rhjax fori_loop of rk4_step vs numba vs solve_rop
    log("per-step cost")
    N, dt = C["step_n"], dt_def_val
    ell_system = eqx.tree_at(lambda s: s.lap, system, EllLaplacian.from_mesh(mesh))

    @eqx.filter_jit
    def rhjax_steps(system, y, dt, n):
        f = lambda u: rop_vector_field(0.0, u, system)  # noqa: E731
        return jax.lax.fori_loop(0, n, lambda _, u: rk4_step(f, u, dt), y)

    n_arr, dt_arr = jnp.asarray(N), jnp.asarray(dt)
    tj = timeit(lambda: rhjax_steps(system, y0, dt_arr, n_arr), repeats=C["repeats"])
    yj = tj.pop("value")
    te = timeit(lambda: rhjax_steps(ell_system, y0, dt_arr, n_arr), repeats=C["repeats"])
    ye = te.pop("value")
    tn = timeit(lambda: nb_steps(y0, N, dt), repeats=C["repeats"])
    yn = tn.pop("value")
    d = runs[default_id]
    per_step = dict(
        n_steps=N, dt=dt,
        rhjax_fori_us=tj["min_s"] / N * 1e6, rhjax_fori_median_us=tj["median_s"] / N * 1e6,
        ell_fori_us=te["min_s"] / N * 1e6, ell_fori_median_us=te["median_s"] / N * 1e6,
        numba_us=tn["min_s"] / N * 1e6, numba_median_us=tn["median_s"] / N * 1e6,
        solve_rop_default_us=(d["run_s"] / d["n_steps"] * 1e6) if d.get("n_steps") else None,
        agree_maxdiff=float(max(np.max(np.abs(np.asarray(yj[0]) - yn[0])), np.max(np.abs(np.asarray(yj[1]) - yn[1])))),
        ell_agree_maxdiff=float(max(np.max(np.abs(np.asarray(ye[0]) - yn[0])),
                                    np.max(np.abs(np.asarray(ye[1]) - yn[1])))),
    )
    per_step["ratio_fori_vs_numba"] = per_step["rhjax_fori_us"] / per_step["numba_us"]
    per_step["ratio_ell_vs_numba"] = per_step["ell_fori_us"] / per_step["numba_us"]
    if per_step["solve_rop_default_us"]:
        per_step["ratio_solve_rop_vs_numba"] = per_step["solve_rop_default_us"] / per_step["numba_us"]
    compile_s["fori_rk4_loop"] = tj["first_s"] - tj["median_s"]
    compile_s["fori_rk4_loop_ell"] = te["first_s"] - te["median_s"]
    R["per_step"] = per_step
    log("  ", per_step)

    # --- batched throughput: vmap over B values of k2
    log("batched throughput")
    B, NB = C["batch"], C["batch_steps"]
    k2s = jnp.linspace(0.9, 1.1, B - 1) * float(params.k2)
    k2s = jnp.sort(jnp.concatenate([k2s, jnp.asarray([float(params.k2)])]))  # includes the default
    i0 = int(jnp.argmin(jnp.abs(k2s - float(params.k2))))

    @eqx.filter_jit
    def batched(system, k2s, y, dt, n):
        def one(k2):
            s = eqx.tree_at(lambda s: s.params.k2, system, k2)
            f = lambda u: rop_vector_field(0.0, u, s)  # noqa: E731
            return jax.lax.fori_loop(0, n, lambda _, u: rk4_step(f, u, dt), y)

        return jax.vmap(one)(k2s)

    nb_arr = jnp.asarray(NB)
    rep = max(2, C["repeats"] - 2)
    tb = timeit(lambda: batched(system, k2s, y0, dt_arr, nb_arr), repeats=rep)
    yb = tb.pop("value")
    tbe = timeit(lambda: batched(ell_system, k2s, y0, dt_arr, nb_arr), repeats=rep)
    ybe = tbe.pop("value")
    ts1 = timeit(lambda: rhjax_steps(system, y0, dt_arr, nb_arr), repeats=C["repeats"])
    y1 = ts1.pop("value")
    tnb = timeit(lambda: nb_steps(y0, NB, dt), repeats=C["repeats"])
    tnb.pop("value")
    cs = B * mesh.n * NB
    batch = dict(batch=B, steps=NB, k2_range=[float(k2s[0]), float(k2s[-1])],
                 batched_s=tb["min_s"], batched_ell_s=tbe["min_s"],
                 rhjax_batched_cs_per_s=cs / tb["min_s"], ell_batched_cs_per_s=cs / tbe["min_s"],
                 rhjax_single_cs_per_s=mesh.n * NB / ts1["min_s"],
                 numba_single_cs_per_s=mesh.n * NB / tnb["min_s"],
                 finite=bool(jnp.all(jnp.isfinite(yb[0]))),
                 member_vs_single_maxdiff=float(jnp.max(jnp.abs(yb[0][i0] - y1[0]))),
                 ell_vs_segment_maxdiff=float(jnp.max(jnp.abs(ybe[0] - yb[0]))))
    batch["ratio_batched_vs_numba"] = batch["rhjax_batched_cs_per_s"] / batch["numba_single_cs_per_s"]
    batch["ratio_ell_batched_vs_numba"] = batch["ell_batched_cs_per_s"] / batch["numba_single_cs_per_s"]
    compile_s["vmap_batch"] = tb["first_s"] - tb["min_s"]
    compile_s["vmap_batch_ell"] = tbe["first_s"] - tbe["min_s"]
    R["batched"] = batch
    log("  ", batch)

    # --- matched accuracy: time to equilibrium vs scipy's best
    def ok_rows(prefix):
        return [r for r in runs if r["family"].startswith(prefix) and r.get("converged") and "error" in r]

    scipy_rows, rhjax_rows, numba_rows = ok_rows("scipy"), ok_rows("rhjax"), ok_rows("numba")
    e0 = runs[scene_id].get("error")
    matched = dict(default_label=runs[scene_id]["label"], default_error=e0,
                   default_run_s=runs[scene_id].get("run_s"), default_wall_s=runs[scene_id].get("wall_s"),
                   plain_rk4_label=runs[default_id]["label"], plain_rk4_error=runs[default_id].get("error"),
                   plain_rk4_run_s=runs[default_id].get("run_s"))
    if e0 is not None:
        sc = [r for r in scipy_rows if r["error"] <= 2 * e0]
        if sc:
            best = min(sc, key=lambda r: r["run_s"])
            matched.update(scipy_best_label=best["label"], scipy_best_s=best["run_s"], scipy_best_error=best["error"],
                           speedup_default_vs_scipy=best["run_s"] / runs[scene_id]["run_s"])
        sc = [r for r in scipy_rows if r["error"] <= 2 * (runs[default_id].get("error") or 0)]
        if sc:
            best = min(sc, key=lambda r: r["run_s"])
            matched.update(plain_rk4_scipy_best_label=best["label"], plain_rk4_scipy_best_s=best["run_s"],
                           speedup_plain_rk4_vs_scipy=best["run_s"] / runs[default_id]["run_s"])
    levels = []
    for lev in (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8):
        row = dict(error_at_most=lev)
        for name, rows in (("rhjax", rhjax_rows), ("scipy", scipy_rows), ("numba", numba_rows)):
            c = [r for r in rows if r["error"] <= lev]
            if c:
                b = min(c, key=lambda r: r["run_s"])
                row[f"{name}_s"], row[f"{name}_how"] = b["run_s"], b["label"]
        if "rhjax_s" in row and "scipy_s" in row:
            row["speedup_vs_scipy"] = row["scipy_s"] / row["rhjax_s"]
        levels.append(row)
    matched["by_accuracy"] = levels
    R["matched_accuracy"] = matched
    R["compile_s"] = compile_s
    R["runs"] = runs

    # --- targets
    R["targets"] = dict(
        per_step_within_3x_numba=dict(value=per_step["ratio_fori_vs_numba"], target="<= 3",
                                      met=per_step["ratio_fori_vs_numba"] <= 3,
                                      solve_rop_value=per_step.get("ratio_solve_rop_vs_numba"),
                                      with_ell_laplacian=per_step["ratio_ell_vs_numba"]),
        batched_at_least_numba=dict(value=batch["ratio_batched_vs_numba"], target=">= 1",
                                    met=batch["ratio_batched_vs_numba"] >= 1,
                                    with_ell_laplacian=batch["ratio_ell_batched_vs_numba"]),
        equilibrium_10x_faster_than_scipy=dict(value=matched.get("speedup_default_vs_scipy"), target=">= 10",
                                               met=(matched.get("speedup_default_vs_scipy") or 0) >= 10),
    )

    # --- plot and tables
    plot(R, runs)
    path = R.write()
    print_tables(R)
    log(f"wrote {path}  ({R['script_wall_s']:.1f} s)")


def plot(R, runs):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5))
    fams = sorted({r["family"] for r in runs})
    markers = dict(zip(fams, "osD^v<>ph*Xx+"))
    for fam in fams:
        pts = [(r["run_s"], r["error"]) for r in runs if r["family"] == fam and "error" in r and r.get("run_s")]
        conv = [r.get("converged") for r in runs if r["family"] == fam and "error" in r and r.get("run_s")]
        if not pts:
            continue
        x, y = np.array(pts).T
        y = np.maximum(y, 1e-16)
        ax.scatter(x[np.array(conv)], y[np.array(conv)], marker=markers[fam], label=fam)
        if not all(conv):
            ax.scatter(x[~np.array(conv)], y[~np.array(conv)], marker=markers[fam], facecolors="none",
                       edgecolors="grey")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("run time to equilibrium [s] (compile excluded)")
    ax.set_ylabel("‖Ra − Ra_ref‖∞ / ‖Ra_ref‖∞")
    P = R["problem"]
    ax.set_title(f"ROP Fig 2A equilibrium, {P['n_compartments']} compartments "
                 f"({'quick' if R['quick'] else 'full'}; hollow = not converged)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    R.savefig(fig, dpi=120)
    plt.close(fig)


def print_tables(R):
    cols = [("label", "run", ""), ("error", "error", ".2e"), ("run_s", "run s", ".3g"), ("wall_s", "wall s", ".3g"),
            ("n_steps", "steps", "d"), ("t_equilibrium", "t_eq", ".4g"), ("residual", "residual", ".1e"),
            ("converged", "conv", ""), ("status", "status", "")]
    print(fmt_table(R["runs"], cols))
    print()
    print(fmt_table(R["matched_accuracy"]["by_accuracy"],
                    [("error_at_most", "error ≤", ".0e"), ("rhjax_s", "rhjax s", ".3g"), ("rhjax_how", "rhjax how", ""),
                     ("scipy_s", "scipy s", ".3g"), ("scipy_how", "scipy how", ""), ("numba_s", "numba s", ".3g"),
                     ("speedup_vs_scipy", "scipy/rhjax", ".2f")]))
    print()
    for k in ("per_step", "batched", "matched_accuracy", "targets", "compile_s"):
        v = R[k]
        if k == "matched_accuracy":
            v = {a: b for a, b in v.items() if a != "by_accuracy"}
        print(k, v)


if __name__ == "__main__":
    main()
