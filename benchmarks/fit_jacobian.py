"""Orientation-fit Jacobian cost: this checkout against the previous main, interleaved processes, same run.

One `fits/orientation_fit.jacobian` (reverse mode through the wall's implicit adjoint: the 123 present
pixels of the default study data as rows, log(E ratio, P ratio, R) as columns) per call: the first call
(compile included; after a first `field`, the host solve and the forward program every fit compiles first)
and four warm calls at nearby points, each also (where the version has it) as an LM fit runs it after an accepted
trial: `jacobian(..., at=(u*, tangent))` with the equilibrium that trial's `field` found. Each version runs in its own process (PYTHONPATH
at its tree), `--repeats` times, alternating, so that the box's drift hits both alike.

    python benchmarks/fit_jacobian.py --previous /tmp/prevmain [--h 2.5] [--repeats 2] [--out DIR]

Results: benchmarks/results/fit_jacobian.json (with the machine described).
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


def worker(root: str, h: float) -> dict:
    sys.path.insert(0, str(Path(root) / "fits"))
    import numpy as np  # noqa: PLC0415

    import orientation_fit as of  # noqa: PLC0415
    from _common import exit_if_mixed, rhjax_origin  # noqa: PLC0415
    from rhjax.wall import wall_model  # noqa: PLC0415

    exit_if_mixed()
    model = wall_model(h=h)
    pix = of.pixels(model)
    q = of.true_field(model, pix, of.TRUTH)
    angle, mask = of.synthetic(q, pix, np.random.default_rng(1), jitter_deg=10.0, sector_start=0.25 * np.pi)
    keep = np.flatnonzero(mask > 0)
    pix, angle, mask = of.take(pix, keep), angle[keep], np.ones(keep.size)
    z = np.log([0.72, 1.9, 2.4])
    t = time.perf_counter()
    _, u0 = of.field(model, pix, z)  # what a fit compiles first: the host solve and the field program
    field_first = time.perf_counter() - t
    t = time.perf_counter()
    _, J, _, u = of.jacobian(model, pix, z, angle, mask, u0)
    first = time.perf_counter() - t
    warm, warm_at = [], []
    for k in range(4):
        zk = z + 1e-4 * (k + 1)
        t = time.perf_counter()
        of.jacobian(model, pix, zk, angle, mask, u)
        warm.append(time.perf_counter() - t)
        try:  # as an LM fit runs it: at the equilibrium its accepted trial found (versions with `at=`)
            _, uk, tk = of.field(model, pix, zk + 1e-4, u, tangent=True)
            t = time.perf_counter()
            of.jacobian(model, pix, zk + 1e-4, angle, mask, at=(uk, tk))
            warm_at.append(time.perf_counter() - t)
        except TypeError:
            pass
    return {"rows": int(J.shape[0]), "field_first_s": field_first, "first_s": first,
            "startup_s": field_first + first, "warm_s": warm, "warm_min_s": min(warm),
            "warm_at_s": warm_at, "warm_at_min_s": min(warm_at) if warm_at else None,
            "dofs": model.system.n_free, "J_row0": J[0].tolist(), **rhjax_origin()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--previous", default="", help="checkout of the previous main (required)")
    ap.add_argument("--h", default="2.5", help="wall mesh size (default: the study mesh, 2.5)")
    ap.add_argument("--repeats", default="2", help="interleaved pairs of processes (≥ 1, default 2)")
    ap.add_argument("--out", default=None, help="results folder (default benchmarks/results)")
    ap.add_argument("--worker", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:  # the rhjax of the checkout on its PYTHONPATH (reported: rhjax_origin)
        print("RESULT " + json.dumps(worker(args.worker, float(args.h))), flush=True)
        return
    sys.path.insert(0, str(HERE))
    from _common import COUNT, RESULTS_DIR, check_out, checked, checkout, machine, worker_result, write_json  # noqa: PLC0415
    from rhjax.scenes.registry import wall_h_spec  # noqa: PLC0415

    h = checked(ap, "--h", args.h, wall_h_spec(20.0))  # the wall scenes' range (`rhjax run --set h=`)
    repeats = checked(ap, "--repeats", args.repeats, COUNT)
    if not args.previous:
        ap.error("--previous DIR (a checkout of the previous main) is required")
    previous = checkout(ap, "--previous", args.previous)
    check_out(ap, args.out)

    out = {"machine": machine(), "h": h, "runs": []}
    for _ in range(repeats):
        for name, root in (("previous", previous), ("this", str(REPO))):
            env = dict(os.environ, PYTHONPATH=root, RHJAX_NO_CACHE="1")
            cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", root, "--h", str(h)]
            p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd="/tmp")
            rec = {"version": name, **worker_result(p, f"{name} worker", root=root)}
            out["runs"].append(rec)
            print(name, f"field first {rec['field_first_s']:.1f} s, Jacobian first {rec['first_s']:.1f} s, "
                  f"warm min {rec['warm_min_s']:.2f} s, after a trial (at=) {rec['warm_at_min_s']} s", flush=True)
    out["machine_after"] = machine()
    print("wrote", write_json((Path(args.out) if args.out else RESULTS_DIR) / "fit_jacobian.json", out))


if __name__ == "__main__":
    main()
