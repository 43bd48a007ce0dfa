"""Peak resident memory of a ROP scene against `rhjax.resources.rop_cost` (issue 13, the memory estimate).

Each (scene, N) runs `rhjax.run_scene(scene, {"n_compartments": N})` in a fresh Python process and reports
that process's peak resident set (`VmHWM` of /proc/self/status, `ru_maxrss` elsewhere: XLA's buffers included,
which tracemalloc does not see), its resident set after importing rhjax and starting JAX's CPU runtime (the base),
compiled cold (`RHJAX_NO_CACHE=1`), and the estimate `rhjax.scenes.cost.scene_cost` gives the same run.

    python benchmarks/rop_memory.py --sizes 286,1000,2000,4000 --scenes fig2a,fig2c

Prints one JSON line per run (MB = 1e6 bytes); nothing is written.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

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
    cold (`RHJAX_NO_CACHE=1`: the compiler's own memory is part of a first run's peak)."""
    env = {**os.environ, "RHJAX_NO_CACHE": "1"}
    out = subprocess.run([sys.executable, "-c", WORKER, scene, str(n), json.dumps(overrides or {})],
                         capture_output=True, text=True, check=True, env=env)
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="286,1000,2000,4000")
    ap.add_argument("--scenes", default="fig2a,fig2c")
    ap.add_argument("--set", action="append", default=[], help="KEY=JSON override, e.g. solver='\"rk4\"'")
    args = ap.parse_args()
    extra = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
    for scene in args.scenes.split(","):
        for n in map(int, args.sizes.split(",")):
            print(json.dumps(measure(scene, n, extra)), flush=True)
