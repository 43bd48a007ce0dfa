"""ROP fast path (issue 13): time to the fig2a equilibrium, RK4 / ETDRK4 / Rodas4 (+ polish) vs scipy BDF; batches.

One process, one mesh (286 compartments), the same initial state. rhjax runs are timed warm (second call;
the first call's compile is reported beside it); each rhjax equilibrium is Newton-polished to residual
≤ 1e-13. scipy `solve_ivp` BDF with the sparse analytic Jacobian (`rop_accuracy.numpy_model`) runs to
residual 1e-8 (the issue's peer). `--scaling` adds LSODA with the banded Jacobian (`rop_accuracy.banded_model`,
RCM order) and, for both, runs to residual 1e-5 finished by Newton with scipy's sparse LU to 1e-13 (the same
recipe as rhjax's; the only peers that reach the issue's residual ≤ 1e-10). Distances are ‖ΔRa‖₂/‖Ra‖₂ to the RK4 equilibrium at half the default
step (the "fine RK4" of tests/test_rop_fast.py).

Batches: 64 parameter sets (k2 spread ±5 %, seeds 0..63) by `solve_rop_batch` (default: vmapped chunks of 4
members, one thread per core; and the whole batch as one vmap on one thread) against 64 sequential single
solves of the same path (`solve_rop(solver="rodas4", polish=False, steady_tol=1e-10)`), all warm;
throughput ratio = sequential time / batched time.

Writes `results/rop_fast.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import _common  # noqa: F401  (x64, thread settings)
from _common import Results, checked, checkout, exit_if_mixed, log, parse_args, rhjax_origin, worker_result
from rop_accuracy import banded_model, newton_finish, numba_model, numpy_model, run_scipy

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from rhjax.mesh.cell import cell_mesh  # noqa: E402
from rhjax.rop import (AuxinParams, RK4_STABILITY, RopParams, auxin_equilibrium, initial_state,  # noqa: E402
                       rk4_step, rop_lambda_max, rop_linear_solver, rop_system, rop_vector_field, solve_rop,
                       solve_rop_batch)


def batch(mesh, A, b):
    k2 = 0.015 * (1 + 0.05 * np.linspace(-1, 1, b))
    seeds = list(range(b))

    def timed_batch(**kw):
        solve_rop_batch(mesh, A, RopParams(k2=k2), seeds=seeds, **kw)  # compile
        tic = time.perf_counter()
        out = solve_rop_batch(mesh, A, RopParams(k2=k2), seeds=seeds, **kw)
        jax.block_until_ready(out.Ra)
        return out, time.perf_counter() - tic

    out, t_batch = timed_batch()  # default: chunks of ≤ 4 members, one thread per core
    one_vmap, t_one_vmap = timed_batch(chunk=b, threads=1)  # the whole batch as one vmap on one thread
    ys = [initial_state(mesh, A, RopParams(k2=float(k)), seed=s) for k, s in zip(k2, seeds)]
    one = dict(solver="rodas4", polish=False, steady_tol=1e-10)
    solve_rop(mesh, A, RopParams(k2=float(k2[0])), y0=ys[0], **one)  # compile
    tic = time.perf_counter()
    sols = [solve_rop(mesh, A, RopParams(k2=float(k)), y0=y, **one) for k, y in zip(k2, ys)]
    t_seq = time.perf_counter() - tic
    diff = max(float(np.max(np.abs(np.asarray(o.Ra[k]) - np.asarray(s.Ra))) / float(np.max(s.Ra)))
               for o in (out, one_vmap) for k, s in enumerate(sols))
    r = dict(members=b, batched_s=t_batch, one_vmap_one_thread_s=t_one_vmap, sequential_s=t_seq,
             throughput_ratio=t_seq / t_batch, one_vmap_throughput_ratio=t_seq / t_one_vmap,
             max_member_diff=diff, converged=int(np.sum(np.asarray(out.converged))),
             steps_min_max=[int(np.min(out.n_steps)), int(np.max(out.n_steps))])
    log(r)
    return r


def rk4_batch(b, steps, repeats=5):
    """The RK4 path batched: compartment-steps per second of `solve_rop_batch(solver="rk4")` (batch last, one
    chunk per thread, and as one program on one thread) and of a `jax.vmap` of single RK4 loops (batch first),
    against the numba loop (one core), on fig2a, `b` values of k2 (±10 %), a fixed number of steps at the
    default step (min of `repeats`, warm; the threads are the machine's affinity in the results' `machine`)."""
    mesh = cell_mesh(n_compartments=286)
    A = auxin_equilibrium(mesh, AuxinParams())
    P = RopParams()
    y0 = initial_state(mesh, A, P)
    system = rop_system(mesh, A, P)
    k2 = float(P.k2) * np.linspace(0.9, 1.1, b)
    dt = 0.8 * RK4_STABILITY / rop_lambda_max(system, y0)
    dt = min(dt, 0.8 * RK4_STABILITY / rop_lambda_max(rop_system(mesh, A, RopParams(k2=float(k2[-1]))), y0))
    t_max = steps * dt * (1 - 1e-9)  # exactly `steps` steps: steady_tol 0 never stops the loop early

    @eqx.filter_jit
    def vmapped(system, k2s, y, dt, n):
        def one(k):
            s = eqx.tree_at(lambda s: s.params.k2, system, k)
            return jax.lax.fori_loop(0, n, lambda _, u: rk4_step(lambda v: rop_vector_field(0.0, v, s), u, dt), y)
        return jax.vmap(one)(k2s)

    nb_steps, _ = numba_model(mesh, A, P)
    runs = {
        "batch_last": lambda: jax.block_until_ready(solve_rop_batch(
            mesh, A, RopParams(k2=k2), y0=y0, solver="rk4", dt=dt, steady_tol=0.0, t_max=t_max, check_every=steps)),
        "batch_last_one_thread": lambda: jax.block_until_ready(solve_rop_batch(
            mesh, A, RopParams(k2=k2), y0=y0, solver="rk4", dt=dt, steady_tol=0.0, t_max=t_max, check_every=steps,
            threads=1)),
        "vmap": lambda: jax.block_until_ready(vmapped(system, jnp.asarray(k2), y0, jnp.asarray(dt), jnp.asarray(steps))),
        "numba": lambda: nb_steps(y0, steps, dt),
    }
    # repetitions interleaved (this box's noise between consecutive seconds exceeds the effects), min of each
    outs, times = {k: f() for k, f in runs.items()}, {k: [] for k in runs}
    for _ in range(repeats):
        for k, f in runs.items():
            tic = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - tic)
    last, first = outs["batch_last"], outs["vmap"]
    t_last, t_vmap, t_nb = (min(times[k]) for k in ("batch_last", "vmap", "numba"))
    cs = mesh.n * steps
    t_one = min(times["batch_last_one_thread"])
    r = dict(members=b, steps=steps, dt=dt, batch_last_s=t_last, batch_last_one_thread_s=t_one, vmap_s=t_vmap,
             numba_single_s=t_nb, batch_last_one_thread_cs_per_s=b * steps * mesh.n / t_one,
             batch_last_cs_per_s=b * cs / t_last, vmap_cs_per_s=b * cs / t_vmap, numba_cs_per_s=cs / t_nb,
             steps_taken=int(last.n_steps[0]),
             max_diff_batch_last_vs_vmap=float(np.max(np.abs(np.asarray(last.Ra) - np.asarray(first[0])))))
    r["batch_last_over_numba"] = r["batch_last_cs_per_s"] / r["numba_cs_per_s"]
    r["vmap_over_numba"] = r["vmap_cs_per_s"] / r["numba_cs_per_s"]
    r["batch_last_over_vmap"] = r["batch_last_cs_per_s"] / r["vmap_cs_per_s"]
    log(r)
    return r


def _rodas4_rows(sizes):
    """Rodas4 + polish + Arnoldi check (warm, and its first call) at each compartment count, with whatever rhjax
    is importable (the scaling run's workers import a given checkout)."""
    rows = []
    for n in sizes:
        mesh = cell_mesh(n_compartments=n)
        A = auxin_equilibrium(mesh, AuxinParams())
        P = RopParams()
        y0 = initial_state(mesh, A, P)
        tic = time.perf_counter()
        solve_rop(mesh, A, P, solver="rodas4", y0=y0)
        first = time.perf_counter() - tic
        # min of 5 warm calls: on a shared 2-vCPU box single calls of the same solve vary by ±30 %
        warm = min((solve_rop(mesh, A, P, solver="rodas4", y0=y0) for _ in range(5)), key=lambda s: s.wall_time)
        linear = type(rop_linear_solver(rop_system(mesh, A, P).lap)).__name__
        rows.append(dict(n=n, rodas4_run_s=warm.wall_time, rodas4_first_call_s=first, rodas4_steps=warm.n_steps,
                         rodas4_residual=warm.residual, polished=warm.polished, max_growth=warm.max_growth,
                         linear_solver=linear, Ra=np.asarray(warm.Ra).tolist()))
    return rows


def scaling(sizes, budget, previous=""):
    """Rodas4 + polish against scipy BDF (sparse Jacobian) on the fig2a set-up at each compartment count:
    warm seconds, first-call seconds, the distance between the two equilibria; exponents of t ∝ N^k. With
    `previous` (a checkout of the previous main), its Rodas4 runs in a worker process of the same run."""
    def previous_rows():  # the previous main's Rodas4 rows, from a worker process that imports its checkout
        env = dict(os.environ, PYTHONPATH=previous)
        cmd = [sys.executable, str(Path(__file__).resolve()), "--scaling-worker", ",".join(map(str, sizes))]
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd="/tmp")
        # the worker must have imported the previous checkout's rhjax, not this one's
        return {r["n"]: r for r in worker_result(p, "previous-main worker", root=previous)["rows"]}

    # the previous main runs before and after this checkout's rows and keeps its faster run of each size, so a
    # slow spell of the shared box during one of the two does not decide the ratio
    before = previous_rows() if previous else None
    mine = _rodas4_rows(sizes)
    prev = None
    if previous:
        after = previous_rows()
        prev = {n: min(before[n], after[n], key=lambda r: r["rodas4_run_s"]) for n in before}
    out = []
    for row in mine:
        n = row["n"]
        mesh = cell_mesh(n_compartments=n)
        A = auxin_equilibrium(mesh, AuxinParams())
        P = RopParams()
        y0 = initial_state(mesh, A, P)
        model = numpy_model(mesh, A, P)
        z0 = np.concatenate([np.asarray(y0[0]), np.asarray(y0[1])])
        ra = np.asarray(row.pop("Ra"))
        # scipy's peers at two tolerances each: BDF with the sparse Jacobian, LSODA with the banded one
        # (RCM order); "scipy's best" is the fastest that converged to the same equilibrium (distance ≤ 1e-3)
        peers = {}
        # Each to residual 1e-8 (no finish), and, as rhjax does, to 1e-5 and then a Newton finish to 1e-13
        # (`newton_finish`, scipy's sparse LU): only these reach the residual ≤ 1e-10.
        for method, rtol, finish in (("BDF", 1e-6, False), ("BDF", 1e-4, False), ("LSODA-banded", 1e-6, False),
                                     ("LSODA-banded", 1e-4, False), ("BDF", 1e-4, True), ("LSODA-banded", 1e-4, True)):
            m = banded_model(mesh, model) if method == "LSODA-banded" else model

            def peer():
                o = run_scipy(method, rtol, 1e-5 if finish else 1e-8, 2e5, budget, m, z0)
                o["its"] = None
                if finish and o["z"] is not None:
                    tic = time.perf_counter()
                    o["z"], o["its"], ok = newton_finish(model, o["z"])
                    o["wall_s"] += time.perf_counter() - tic
                    o["converged"] = o["converged"] and ok
                return o

            # the faster of 3 runs, as Rodas4 gets the fastest of 5 warm calls (a peer that timed out runs once)
            runs = [peer()]
            runs += [peer() for _ in range(2)] if runs[0]["converged"] else []
            o = min(runs, key=lambda r: r["wall_s"])
            z, its = o.pop("z"), o.pop("its")
            dist = None if z is None else float(np.linalg.norm(z[:n] - ra) / np.linalg.norm(ra))
            peers[f"{method} rtol {rtol:g}" + (" to 1e-5 + Newton" if finish else "")] = dict(
                run_s=o["wall_s"], converged=o["converged"], steps=o.get("n_steps"), newton_iterations=its,
                dist_to_rodas4=dist, residual_1e_10=bool(finish and o["converged"]))
        bdf = peers["BDF rtol 1e-06"]
        row.update(bdf_run_s=bdf["run_s"], bdf_converged=bdf["converged"], bdf_steps=bdf["steps"],
                   dist_rodas4_bdf=bdf["dist_to_rodas4"], scipy=peers)
        row["bdf_over_rodas4"] = row["bdf_run_s"] / row["rodas4_run_s"]
        same = {k: v for k, v in peers.items() if v["converged"] and v["dist_to_rodas4"] is not None
                and v["dist_to_rodas4"] <= 1e-3}
        best = min(same, key=lambda k: same[k]["run_s"]) if same else None
        row.update(scipy_best=best, scipy_best_s=same[best]["run_s"] if best else None,
                   scipy_best_over_rodas4=same[best]["run_s"] / row["rodas4_run_s"] if best else None)
        tight = {k: v for k, v in same.items() if v["residual_1e_10"]}  # the "residual ≤ 1e-10"
        best10 = min(tight, key=lambda k: tight[k]["run_s"]) if tight else None
        row.update(scipy_best_1e10=best10, scipy_best_1e10_s=tight[best10]["run_s"] if best10 else None,
                   scipy_best_1e10_over_rodas4=tight[best10]["run_s"] / row["rodas4_run_s"] if best10 else None)
        if prev is not None:
            pr = prev[n]
            row.update(previous_run_s=pr["rodas4_run_s"], previous_first_call_s=pr["rodas4_first_call_s"],
                       previous_linear_solver=pr["linear_solver"], previous_over_this=pr["rodas4_run_s"] / row["rodas4_run_s"],
                       dist_previous=float(np.linalg.norm(np.asarray(pr["Ra"]) - ra) / np.linalg.norm(ra)))
        log({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in row.items()})
        out.append(row)
    ln = np.log([r["n"] for r in out])
    keys = ("rodas4_run_s", "bdf_run_s", "scipy_best_s", "scipy_best_1e10_s") + (("previous_run_s",) if prev is not None else ())
    exps = {k: float(np.polyfit(ln, np.log([r[k] for r in out]), 1)[0]) for k in keys} if len(out) > 1 else {}
    return dict(rows=out, exponents=exps, previous=previous or None)


def main():
    def options(ap):
        ap.add_argument("--scaling", default="", help="comma-separated compartment counts: only the Rodas4-vs-BDF "
                        "scaling run (e.g. 286,1000,4000; writes results/rop_scaling.json)")
        ap.add_argument("--previous", default="", help="with --scaling: a checkout of the previous main, whose "
                        "Rodas4 runs in a worker process of the same run")
        ap.add_argument("--scaling-worker", default="", help=argparse.SUPPRESS)
        ap.add_argument("--rk4-batch", default="", help="comma-separated batch sizes: only the batched RK4 "
                        "throughput against numba (e.g. 16,64; writes results/rop_rk4_batch.json)")

    def check(ap, args):
        if args.scaling_worker:  # a worker of another checkout: its sizes were checked by the parent
            args.scaling_worker = [int(v) for v in args.scaling_worker.split(",")]
            return
        from _common import COUNT  # noqa: PLC0415
        from rhjax.scenes.registry import ROP_SETTINGS  # noqa: PLC0415

        # compartment counts in the scenes' range (`rhjax run --set n_compartments=`), batch sizes ≥ 1
        args.scaling = checked(ap, "--scaling", args.scaling or None, ROP_SETTINGS["n_compartments"], many=True)
        args.rk4_batch = checked(ap, "--rk4-batch", args.rk4_batch or None, COUNT, many=True)
        if args.scaling and args.rk4_batch:
            ap.error("--scaling and --rk4-batch are separate runs: give one of them")
        if args.previous and not args.scaling:
            ap.error("--previous is only used with --scaling N[,N...]")
        args.previous = checkout(ap, "--previous", args.previous)

    args = parse_args(__doc__.splitlines()[0], options, check)
    if args.scaling_worker:
        exit_if_mixed()
        rows = _rodas4_rows(args.scaling_worker)
        print("RESULT " + json.dumps(dict(rows=rows, **rhjax_origin())), flush=True)
        return
    if args.rk4_batch:
        R = Results("rop_rk4_batch", quick=args.quick, out=args.out)
        R["runs"] = [rk4_batch(v, 200 if args.quick else 2000) for v in args.rk4_batch]
        R.write()
        return
    if args.scaling:
        R = Results("rop_scaling", quick=False, out=args.out)
        R["scaling"] = scaling(args.scaling, 600.0, args.previous)
        log(R["scaling"]["exponents"])
        R.write()
        return
    R = Results("rop_fast", quick=args.quick, out=args.out)
    mesh = cell_mesh(n_compartments=64 if args.quick else 286)
    A = auxin_equilibrium(mesh, AuxinParams())
    P = RopParams()
    y0 = initial_state(mesh, A, P)
    lam = rop_lambda_max(rop_system(mesh, A, P), y0)
    fine = solve_rop(mesh, A, P, dt=0.4 * RK4_STABILITY / lam)
    ref = np.asarray(fine.Ra)

    def dist(Ra):
        return float(np.linalg.norm(np.asarray(Ra) - ref) / np.linalg.norm(ref))

    rows = []
    for label, kw in [("rhjax rk4 + polish (default)", {}), ("rhjax etdrk4 + polish", dict(solver="etdrk4")),
                      ("rhjax rodas4 + polish", dict(solver="rodas4")),
                      ("rhjax rodas4 rtol 1e-3 + polish", dict(solver="rodas4", rtol=1e-3)),
                      ("rhjax rodas4 to 1e-10, no polish, no stability check",
                       dict(solver="rodas4", polish=False, steady_tol=1e-10))]:
        tic = time.perf_counter()
        first = solve_rop(mesh, A, P, **kw)
        t_first = time.perf_counter() - tic
        warm = min((solve_rop(mesh, A, P, **kw) for _ in range(2)), key=lambda s: s.wall_time)
        rows.append(dict(label=label, run_s=warm.wall_time, first_call_s=t_first, n_steps=warm.n_steps,
                         t_equilibrium=warm.t_equilibrium, residual=warm.residual, polished=warm.polished,
                         max_growth=warm.max_growth, dist_to_fine_rk4=dist(warm.Ra)))
        del first
    model = numpy_model(mesh, A, P)
    z0 = np.concatenate([np.asarray(y0[0]), np.asarray(y0[1])])
    o = run_scipy("BDF", 1e-6, 1e-8, 2e5, 120.0, model, z0)
    z = o.pop("z")
    rows.append(dict(label="scipy BDF sparse Jacobian rtol=1e-6 to residual 1e-8", run_s=o["wall_s"],
                     n_steps=o.get("n_steps"), nlu=o.get("nlu"), t_equilibrium=o.get("t_equilibrium"),
                     residual=o.get("residual"), dist_to_fine_rk4=None if z is None else dist(z[:mesh.n])))
    R["batch"] = batch(mesh, A, 8 if args.quick else 64)
    R["fine_rk4"] = dict(n_steps=fine.n_steps, run_s=fine.wall_time, polished=fine.polished)
    R["rows"] = rows
    for r in rows:
        log({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items()})
    R.write()


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    main()
