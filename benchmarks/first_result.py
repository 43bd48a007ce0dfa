"""Time to the first wall number in a fresh process (issue 12): the host sparse solver against the in-program
dense LU (`solver="dense"`), with JAX's persistent compile cache cold and warm, and the previous main's sparse
path in the same run (`--previous DIR`).

What a notebook user or a new `rhjax` command waits for: build the model, the first `alignment_value` (its
Newton program compiled, or loaded from the persistent cache), the first `alignment_and_grad`, then one more
of each (warm, new parameter values: no compile). JAX never writes a program that holds a host callback
(`jax.pure_callback`) to its persistent cache: until 2026-12-18 the sparse solver (PARDISO or SuperLU through
`rhjax.linalg.sparse`'s one callback) was one, so every process compiled the wall's programs again; now on a CPU
it is an XLA custom call, which the cache keeps, as it keeps `solver="dense"`'s programs (no callback at all).
Each row is its own subprocess; "cold" starts from an empty cache folder, "warm" is the next process on the
same folder. `--previous DIR` adds the rows of a checkout of the previous main (its `auto` path through the
`pure_callback`), run with `PYTHONPATH=DIR`: the same-run baseline.

    python benchmarks/first_result.py [--quick] [--h 4,2.5] [--previous DIR] [--out DIR]

`--quick`: h = 4 only. Writes `results/first_result[_quick].json`.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import _common  # noqa: F401  (x64, thread settings)
from _common import Results, checked, checkout, log, parse_args, worker_result

from rhjax.scenes.registry import wall_h_spec  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

_WORKER = r"""
import json, sys, time
t0 = time.perf_counter()
import rhjax
from rhjax.wall import WallModel
from rhjax.mesh.wall import patch_mesh
from rhjax.shell.newton import NewtonOptions
h, solver = float(sys.argv[1]), sys.argv[2]
out = {}
tic = time.perf_counter(); m = WallModel(patch_mesh(h=h), options=NewtonOptions(solver=solver))
out["import_s"], out["model_s"] = tic - t0, time.perf_counter() - tic
def timed(key, f):
    tic = time.perf_counter(); r = f(); out[key] = time.perf_counter() - tic; return r
a = timed("first_alignment_s", lambda: m.alignment_value(m.params(E_ratio=0.7, P_ratio=2.0)))[0]
g = timed("first_gradient_s", lambda: m.alignment_and_grad(m.params(E_ratio=0.7, P_ratio=2.0)))
timed("warm_alignment_s", lambda: m.alignment_value(m.params(E_ratio=0.75, P_ratio=1.8)))
timed("warm_gradient_s", lambda: m.alignment_and_grad(m.params(E_ratio=0.75, P_ratio=1.8)))
out.update(total_s=time.perf_counter() - t0, alignment=a, dE=float(g[1].E_ratio), n_free=int(m.system.n_free),
           solver_ran=g[3].solver)
sys.path.insert(0, sys.argv[3])  # benchmarks/: which rhjax every module came from
from _common import rhjax_origin
print("RESULT " + json.dumps(out | rhjax_origin()), flush=True)
"""


def run_worker(h, solver, cache, root=None):
    """One row in a fresh process importing the rhjax of the checkout `root` (default: this one), which the
    worker's `rhjax_origin()` must show it did (every module)."""
    root = str(root or REPO)
    env = dict(os.environ, XDG_CACHE_HOME=cache, PYTHONPATH=root)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.pop("RHJAX_NO_CACHE", None)
    # `-c` puts the working folder first on sys.path: run in the checkout whose code is measured
    p = subprocess.run([sys.executable, "-c", _WORKER, str(h), solver, str(Path(__file__).resolve().parent)], env=env,
                       capture_output=True, text=True, cwd=root)
    return worker_result(p, f"worker h={h} solver={solver} ({root})", root=root)


def main():
    def extra(ap):
        ap.add_argument("--h", default=None, help="comma-separated mesh sizes (default 4,2.5; --quick: 4)")
        ap.add_argument("--previous", default="", help="checkout of the previous main: its sparse path, same run")

    def check(ap, args):  # mesh sizes in the wall scenes' range (`rhjax run --set h=`)
        args.h = checked(ap, "--h", args.h or ("4" if args.quick else "4,2.5"), wall_h_spec(20.0), many=True)
        args.previous = checkout(ap, "--previous", args.previous)

    args = parse_args(__doc__.splitlines()[0], extra, check)
    R = Results("first_result", quick=args.quick, out=args.out)
    sizes = args.h
    rows = []
    versions = [("this", "auto", None), ("this", "dense", None)]
    if args.previous:
        versions.insert(0, ("previous", "auto", args.previous))
    for h in sizes:
        for code, solver, root in versions:
            with tempfile.TemporaryDirectory() as cache:
                for state in ("cold", "warm"):
                    r = dict(h=h, code=code, solver=solver, cache=state, **run_worker(h, solver, cache, root))
                    log({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()})
                    rows.append(r)
    R["rows"] = rows
    by = {(r["h"], r["solver"], r["cache"]): r for r in rows if r["code"] == "this"}
    prev = {(r["h"], r["cache"]): r for r in rows if r["code"] == "previous"}

    def first(r):
        return r["first_alignment_s"] + r["first_gradient_s"]

    R["ratios"] = {
        f"h={h:g}": dict(
            **({} if not prev else dict(
                # the previous main's sparse path against this one's, each with a warm cache
                first_numbers_warm_cache_previous_over_this=first(prev[h, "warm"]) / first(by[h, "auto", "warm"]),
                warm_alignment_previous_over_this=prev[h, "warm"]["warm_alignment_s"] / by[h, "auto", "warm"]["warm_alignment_s"],
                alignment_difference_previous=abs(prev[h, "warm"]["alignment"] - by[h, "auto", "warm"]["alignment"]))),
            # the first alignment + first gradient in a fresh process with a warm cache: sparse / dense
            first_numbers_warm_cache=first(by[h, "auto", "warm"]) / first(by[h, "dense", "warm"]),
            warm_alignment_dense_over_sparse=by[h, "dense", "warm"]["warm_alignment_s"] / by[h, "auto", "warm"]["warm_alignment_s"],
            warm_gradient_dense_over_sparse=by[h, "dense", "warm"]["warm_gradient_s"] / by[h, "auto", "warm"]["warm_gradient_s"],
            alignment_difference=abs(by[h, "dense", "warm"]["alignment"] - by[h, "auto", "warm"]["alignment"]),
            gradient_relative_difference=abs(by[h, "dense", "warm"]["dE"] / by[h, "auto", "warm"]["dE"] - 1.0))
        for h in sizes}
    log(R["ratios"])
    R.write()


if __name__ == "__main__":
    main()
