"""Peak resident memory of a ROP scene against `rhjax.resources.rop_cost` (issue 13, the memory estimate).

Each (scene, N) runs `rhjax.run_scene(scene, {"n_compartments": N})` in a fresh Python process and reports
that process's peak resident set (`VmHWM` of /proc/self/status, `ru_maxrss` only where there is no /proc: XLA's
buffers included, which tracemalloc does not see), its resident set after importing rhjax and starting JAX's CPU
runtime (the base), compiled cold (`RHJAX_NO_CACHE=1`), and the estimate `rhjax.scenes.cost.scene_cost` gives the
same run.

    python benchmarks/rop_memory.py [--quick] [--sizes 286,1000,2000,4000] [--scenes fig2a,fig2c] [--out DIR]

`--sizes` are compartment counts in the scenes' range, `--scenes` ROP scenes, `--set KEY=JSON` further overrides,
all checked before any run. `--quick`: fig2a at 286 compartments. Prints one JSON line per run (MB = 1e6 bytes) and
writes `results/rop_memory[_quick].json` (the machine described) after each run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import _common  # noqa: F401  (thread settings)
from _common import Results, checked, log, parse_args, worker_result

from rhjax.errors import ParameterError  # noqa: E402
from rhjax.scenes.registry import get_scene  # noqa: E402

WORKER = r"""
import json, resource, sys, time
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
import rhjax
from rhjax.scenes import cost as scene_costs
from rhjax.scenes.registry import get_scene
def peak_bytes():
    # VmHWM: the high-water mark of this process's own memory map. ru_maxrss is not it on Linux: it keeps the
    # high-water mark of the process that forked this one across the exec (a pytest worker that ran big tests
    # before made a fresh process report a 2.5 GB "base")
    try:
        with open("/proc/self/status") as f:
            return next(int(ln.split()[1]) for ln in f if ln.startswith("VmHWM:")) * 1024
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
jnp.zeros(1).block_until_ready()
base = peak_bytes()
scene, n = sys.argv[1], int(sys.argv[2])
over = {"n_compartments": n, **json.loads(sys.argv[3])}
cost = scene_costs.scene_cost(get_scene(scene), get_scene(scene).resolve(over))
t0 = time.perf_counter()
res = rhjax.run_scene(scene, over)
wall = time.perf_counter() - t0
peak = peak_bytes()
print("RESULT " + json.dumps(dict(scene=scene, n=n, overrides=over, base_MB=base / 1e6, peak_MB=peak / 1e6,
                                  estimate_MB=cost.memory / 1e6, seconds=wall, basis=cost.basis,
                                  converged=res.metrics["converged"])), flush=True)
"""


def measure(scene: str, n: int, overrides: dict | None = None) -> dict:
    """Peak RSS of one `run_scene(scene, n_compartments=n)` in a fresh process (module docstring), compiled
    cold (`RHJAX_NO_CACHE=1`: the compiler's own memory is part of a first run's peak). A worker that fails
    raises `SystemExit` with its last line on stderr (its error)."""
    env = {**os.environ, "RHJAX_NO_CACHE": "1"}
    p = subprocess.run([sys.executable, "-c", WORKER, scene, str(n), json.dumps(overrides or {})],
                       capture_output=True, text=True, env=env)
    return worker_result(p, f"worker {scene} n_compartments={n}")


def check(ap, args):
    """Scenes, sizes and overrides read and range-checked as `run_scene` will (the scene's specs), before any run."""
    names = (args.scenes or ("fig2a" if args.quick else "fig2a,fig2c")).split(",")
    args.scenes = []
    for name in names:
        try:
            scene = get_scene(name)
        except ParameterError as exc:
            ap.error(f"--scenes: {exc}")
        if "n_compartments" not in scene.specs():
            ap.error(f"--scenes: scene '{name}' ({scene.kind}) has no compartments: give ROP scenes (e.g. fig2a, fig2c)")
        args.scenes.append(name)
    spec = get_scene(args.scenes[0]).specs()["n_compartments"]
    args.sizes = checked(ap, "--sizes", args.sizes or ("286" if args.quick else "286,1000,2000,4000"), spec, many=True)
    extra = {}
    for item in args.set:
        key, eq, text = item.partition("=")
        try:
            if not eq:
                raise ValueError("expected KEY=JSON")
            extra[key.strip()] = json.loads(text)
        except ValueError as exc:
            ap.error(f"--set {item!r}: {exc}")
    if "n_compartments" in extra:
        ap.error("--set n_compartments: give the sizes with --sizes")
    for name in args.scenes:
        for n in args.sizes:
            try:
                get_scene(name).resolve({"n_compartments": n, **extra})
            except ParameterError as exc:
                ap.error(f"scene '{name}': {exc}")
    args.set = extra


def main():
    def options(ap):
        ap.add_argument("--sizes", default=None, help="comma-separated compartment counts (default "
                        "286,1000,2000,4000; --quick: 286)")
        ap.add_argument("--scenes", default=None, help="comma-separated ROP scenes (default fig2a,fig2c; --quick: fig2a)")
        ap.add_argument("--set", action="append", default=[], help="KEY=JSON override, e.g. solver='\"rk4\"'")

    args = parse_args(__doc__.splitlines()[0], options, check)
    R = Results("rop_memory", quick=args.quick, out=args.out)
    R.update(scenes=args.scenes, sizes=args.sizes, overrides=args.set, complete=False, runs=[])
    for scene in args.scenes:
        for n in args.sizes:
            row = measure(scene, n, args.set)
            log(json.dumps(row))
            R["runs"].append(row)
            R["complete"] = len(R["runs"]) == len(args.scenes) * len(args.sizes)
            path = R.write()  # after every run: an interrupted sweep keeps its finished rows
    log("wrote", path)


if __name__ == "__main__":
    main()
