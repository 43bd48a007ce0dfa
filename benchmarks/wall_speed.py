"""Wall equilibrium speed (issue 12): this checkout against a baseline checkout, in the same run.

Each version runs in its own process (`--worker`, PYTHONPATH pointing at its tree), on the same mesh:

- compile seconds of the forward programs for four wall solves (uniform, soft patch, pressure patch, stiff +
  pressure: the conservative and the follower path, scalar and field E/p) and of the gradient program
  (`alignment_and_grad`), counted from JAX's backend-compile events;
- warm fig3b equilibrium (`solve_shell`, soft patch), Newton steps and factorised tangents (each repetition
  with the load changed by 1e-7, so that no factorisation is found kept from the previous one);
- warm `alignment_value` and `alignment_and_grad` of the differentiable wall (ratio);
- this checkout only: one tangent assembly, one factorisation with each solver, Newton total / (steps × one
  factorisation), "one factorisation" being the one fig3b's (conservative, symmetric) tangent takes.

`--batch B` instead (with `--previous`, that checkout's workers interleaved with this one's): a batch of B wall points (`rhjax.scan.batched` of `shell_point_fn`:
E ratio 0.7, P ratio 1.2…2.4) against the same B points one at a time, both as the scan runs them by default
(one after another in one program, chord steps) and as a vmap (plain Newton), in one process with one CPU
device and in one with two (`--xla_force_host_platform_device_count=2`: one slice of the batch per device);
results/wall_batch[_quick].json.

    python benchmarks/wall_speed.py [--quick] [--baseline /tmp/before] [--previous /tmp/prev] [--out DIR]
    python benchmarks/wall_speed.py --batch 8 [--quick] [--previous /tmp/prev] [--out DIR]

`--baseline` and `--previous` must be checkouts (a folder holding `rhjax/__init__.py`; refused otherwise, before any
run), and each worker reports the rhjax it imported, which must lie in its checkout.
`--quick`: h = 4 (834 dofs); default h = 1 (the paper mesh, 7,281 dofs). Results: benchmarks/results/wall_speed[_quick].json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def worker(h: float, batch: int) -> dict:
    import collections

    import jax
    import numpy as np

    import rhjax  # noqa: F401

    comp = collections.defaultdict(float)

    def listener(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            comp[kw.get("fun_name", "?")] += duration

    jax.monitoring.register_event_duration_secs_listener(listener)
    new = Path(rhjax.__file__).parent.joinpath("mesh").exists()  # the baseline predates rhjax/mesh
    if new:
        from rhjax.mesh.wall import patch_mesh
        from rhjax.wall import wall_model
    else:
        from rhjax.implicit import wall_model
        from rhjax.wallmesh import patch_mesh
    from rhjax.shell import ShellMaterial, pressure_load, solve_shell
    from _common import exit_if_mixed, rhjax_origin  # noqa: PLC0415

    exit_if_mixed()

    out = {"rhjax": str(Path(rhjax.__file__).parent)}
    mesh = patch_mesh(h=h)
    cases = [("uniform", None, None), ("soft", 70.0, None), ("pressure", None, 2.0), ("stiff+pressure", 130.0, 2.0)]
    t0 = time.perf_counter()
    for _, e_patch, ratio in cases:
        solve_shell(mesh, ShellMaterial.with_patch(mesh, 100.0, e_patch, 0.2, 0.5), pressure_load(mesh, 0.2, patch_ratio=ratio))
    out["four_solves_first_s"] = time.perf_counter() - t0
    out["forward_compile_s"] = sum(v for k, v in comp.items() if "equilibrium" in k or "newton" in k.lower()
                                   or "residual" in k or "tangent" in k)
    out["compile_by_program_s"] = {k: round(v, 2) for k, v in comp.items() if v > 0.3}
    mat, ld = ShellMaterial.with_patch(mesh, 100.0, 70.0, 0.2, 0.5), pressure_load(mesh, 0.2)
    # Each repetition perturbs the load by 1e-7: the same values again would find their factorisations kept
    # by rhjax.linalg.sparse's pool (a repeated identical solve factorises nothing), which no real use sees.
    ts = []
    for i in range(3):
        ldi = pressure_load(mesh, 0.2 * (1.0 + 1e-7 * (i + 1)))
        t = time.perf_counter()
        sol = solve_shell(mesh, mat, ldi)
        ts.append(time.perf_counter() - t)
    out["fig3b_warm_s"], out["fig3b_newton_steps"] = min(ts), sol.iterations
    out["fig3b_tangents"] = getattr(sol, "tangents", sol.iterations)
    out["solver"] = getattr(sol, "solver", "superlu")
    model = wall_model(h=h)
    theta = model.params(E_ratio=0.7, P_ratio=2.0)
    before = dict(comp)
    t = time.perf_counter()
    model.alignment_and_grad(theta)
    out["grad_first_s"] = time.perf_counter() - t
    out["grad_compile_s"] = sum(v - before.get(k, 0.0) for k, v in comp.items())
    model.alignment_value(theta)
    tg, ta = [], []
    for i in range(3):  # new values each time (as above)
        th_g = model.params(E_ratio=0.7, P_ratio=2.0 * (1.0 + 1e-7 * (2 * i + 1)))
        th_a = model.params(E_ratio=0.7, P_ratio=2.0 * (1.0 + 1e-7 * (2 * i + 2)))
        t = time.perf_counter(); model.alignment_and_grad(th_g); tg.append(time.perf_counter() - t)  # noqa: E702
        t = time.perf_counter(); model.alignment_value(th_a); ta.append(time.perf_counter() - t)  # noqa: E702
    out["alignment_s"], out["alignment_and_grad_s"] = min(ta), min(tg)
    out["grad_over_value"] = min(tg) / min(ta)
    if new:
        out.update(_linalg(mesh, sol, mat, ld, batch, model, theta))
        out["newton_over_steps_x_factor"] = out["fig3b_warm_s"] / (out["fig3b_newton_steps"] * out["one_factor_s"])
        # chord steps factorise nothing: the cost per factorised tangent is the fairer ratio
        out["newton_over_tangents_x_factor"] = out["fig3b_warm_s"] / (out["fig3b_tangents"] * out["one_factor_s"])
    return out | rhjax_origin()  # last: which rhjax every module came from


def batch_worker(h: float, b: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from rhjax.linalg.sparse import POOL
    from rhjax.scan import batched
    from rhjax.wall import shell_point_fn, wall_model
    from _common import exit_if_mixed, rhjax_origin  # noqa: PLC0415

    exit_if_mixed()
    model = wall_model(h=h)
    pts = {"E_ratio": jnp.full(b, 0.7), "P_ratio": jnp.linspace(1.2, 2.4, b)}
    out = {"devices": jax.device_count(), "points": b}

    def timed(fn, x):
        POOL.clear()  # no factorisation kept from the warm-up call (same values)
        t = time.perf_counter()
        r = jax.block_until_ready(fn(x))
        return r, time.perf_counter() - t

    # the scan's default: the points one after another in one program (lax.map), chord steps; then a vmap
    for mode, point in (("map", shell_point_fn(model)), ("vmap", shell_point_fn(model, vectorize=True))):
        many, one = batched(point), batched(point, shard=False)
        t = time.perf_counter()
        jax.block_until_ready(many(pts))
        out[f"{mode}_batch_first_call_s"] = time.perf_counter() - t
        res, out[f"{mode}_batch_s"] = timed(many, pts)
        jax.block_until_ready(one({k: v[:1] for k, v in pts.items()}))  # compile
        POOL.clear()
        t = time.perf_counter()
        singles = [jax.block_until_ready(one({k: v[i:i + 1] for k, v in pts.items()})) for i in range(b)]
        out[f"{mode}_sequential_s"] = time.perf_counter() - t
        out[f"{mode}_throughput_ratio"] = out[f"{mode}_sequential_s"] / out[f"{mode}_batch_s"]
        a_seq = np.array([float(s["alignment"][0]) for s in singles])
        out[f"{mode}_max_alignment_diff"] = float(np.max(np.abs(np.asarray(res["alignment"]) - a_seq)))
        out[f"{mode}_iterations"] = np.asarray(res["iterations"]).astype(int).tolist()
        if "tangents" in res:  # assembled and factorised tangents per point (batch; singles)
            out[f"{mode}_tangents"] = np.asarray(res["tangents"]).astype(int).tolist()
            out[f"{mode}_sequential_tangents"] = [int(s["tangents"][0]) for s in singles]
        out[f"{mode}_converged"] = int(np.sum(np.asarray(res["converged"])))
        out[f"{mode}_alignment"] = np.asarray(res["alignment"]).tolist()
    out["map_over_vmap_batch"] = out["vmap_batch_s"] / out["map_batch_s"]
    out["max_alignment_diff_map_vs_vmap"] = float(np.max(np.abs(np.array(out["map_alignment"]) - np.array(out["vmap_alignment"]))))
    return out | rhjax_origin()  # last: which rhjax every module came from


def _batches(h: float, b: int, quick: bool, previous: str, out_dir: Path) -> None:
    from _common import machine, worker_result, write_json  # noqa: PLC0415

    out = {"machine": machine(), "h": h, "runs": []}
    trees = [("this", str(REPO))] + ([("previous", previous)] if previous else [])
    for devices in (1, 2):
        for tree, root in trees:  # interleaved: the box's speed drifts
            env = dict(os.environ, PYTHONPATH=root, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
            cmd = [sys.executable, str(Path(__file__).resolve()), "--batch-worker", str(b)] + (["--quick"] if quick else [])
            p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd="/tmp")
            res = worker_result(p, f"batch worker ({tree}, {devices} devices)", root=root)
            out["runs"].append(dict(res, tree=tree))
            print(json.dumps(out["runs"][-1]), flush=True)
    out["machine_after"] = machine()
    print("wrote", write_json(out_dir / f"wall_batch{'_quick' if quick else ''}.json", out))


def _linalg(mesh, sol, mat, ld, batch, model, theta):
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    from rhjax.linalg.sparse import Factorization, PardisoFactorization, pardiso_available
    from rhjax.shell import shell_params, shell_system
    from rhjax.shell.assembly import residual_and_tangent

    system = shell_system(mesh)
    params = shell_params(mat, ld).as_fields(mesh.n_triangles)
    rt = eqx.filter_jit(residual_and_tangent)
    r, data = rt(system, sol.u, params)
    jax.block_until_ready(data)

    def best(fn, k=5):  # min of k: the box's noise is one-sided
        ts = []
        for i in range(k):
            t = time.perf_counter()
            fn(i)
            ts.append(time.perf_counter() - t)
        return min(ts)

    res = {"assembly_s": best(lambda i: jax.block_until_ready(rt(system, sol.u, params)))}
    d = np.asarray(data)
    t = time.perf_counter(); Factorization(d, system.pattern, symmetric_values=True)  # noqa: E702
    res["factor_superlu_s"] = time.perf_counter() - t
    if pardiso_available():
        f = PardisoFactorization(system.pattern)
        t = time.perf_counter(); f.refactor(d); res["analysis_and_factor_pardiso_s"] = time.perf_counter() - t  # noqa: E702
        res["factor_pardiso_s"] = best(lambda i: f.refactor(d * (1.0 + 1e-9 * i)))
        try:  # the factorisation fig3b's conservative path runs (versions with the symmetric one)
            fs = PardisoFactorization(system.pattern, symmetric=True)
            fs.refactor(d)
            res["factor_pardiso_symmetric_s"] = best(lambda i: fs.refactor(d * (1.0 + 1e-9 * i)))
        except TypeError:
            pass
    one = res.get("factor_pardiso_symmetric_s", res.get("factor_pardiso_s", res["factor_superlu_s"]))
    res["assembly_over_factor"] = res["assembly_s"] / one
    res["newton_over_steps_x_factor"] = None  # filled by the caller from fig3b_warm_s
    res["one_factor_s"] = one
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--baseline", default="/tmp/before", help="checkout of the baseline commit (52b26ee; "
                    "default /tmp/before; not used with --batch)")
    ap.add_argument("--previous", default="", help="checkout of the previous main, measured in the same run")
    ap.add_argument("--batch", default=None, help="only the batch benchmark, with this many points (≥ 1)")
    ap.add_argument("--out", default=None, help="results folder (default benchmarks/results)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--batch-worker", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    h = 4.0 if args.quick else 1.0
    if args.worker:  # the workers run the rhjax of the checkout on their PYTHONPATH (and report it: rhjax_origin)
        print("RESULT " + json.dumps(worker(h, 0)), flush=True)
        return
    if args.batch_worker:
        print("RESULT " + json.dumps(batch_worker(h, args.batch_worker)), flush=True)
        return
    sys.path.insert(0, str(HERE))
    from _common import COUNT, RESULTS_DIR, check_out, checked, checkout, machine, worker_result, write_json  # noqa: PLC0415

    batch = checked(ap, "--batch", args.batch, COUNT)
    previous = checkout(ap, "--previous", args.previous)
    baseline = "" if batch else checkout(ap, "--baseline", args.baseline)
    check_out(ap, args.out)
    out_dir = Path(args.out) if args.out else RESULTS_DIR
    if batch:
        _batches(h, batch, args.quick, previous, out_dir)
        return

    out = {"machine": machine(), "h": h, "versions": {}}
    runs = [("baseline", baseline)] + ([("previous", previous)] if previous else []) + [("this", str(REPO))]
    for name, root in runs:
        env = dict(os.environ, PYTHONPATH=root, RHJAX_NO_CACHE="1")  # compile seconds are cold compiles
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker"] + (["--quick"] if args.quick else [])
        t = time.perf_counter()
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd="/tmp")
        out["versions"][name] = worker_result(p, f"{name} worker", root=root) | {"process_s": time.perf_counter() - t}
        print(name, json.dumps(out["versions"][name], indent=1), flush=True)
    n = out["versions"]["this"]
    keys = ("forward_compile_s", "grad_compile_s", "fig3b_warm_s", "alignment_s", "alignment_and_grad_s", "process_s")
    for name, _ in runs[:-1]:
        b = out["versions"][name]
        out[f"ratios_{name}_over_this"] = {k: b[k] / n[k] for k in keys}
        if "assembly_s" in b:
            out[f"ratios_{name}_over_this"]["assembly_s"] = b["assembly_s"] / n["assembly_s"]
    out["machine_after"] = machine()
    path = write_json(out_dir / f"wall_speed{'_quick' if args.quick else ''}.json", out)
    print(json.dumps({k: v for k, v in out.items() if k.startswith("ratios")}, indent=1))
    print("wrote", path)

if __name__ == "__main__":
    main()
