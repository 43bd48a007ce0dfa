"""Implicit gradients, scans and threshold search on the differentiable wall (rhjax.wall), as a user runs them.

    python benchmarks/gradients_scans.py [--quick] [--out DIR]

- **Gradient cost**: `alignment_and_grad` (one forward Newton + one adjoint solve refined on the forward's
  factors + one vjp, two programs) against `alignment_value` (the forward alone), warm, each call with the
  load moved by 1e-9 so that no factorisation is found kept from the previous call; target ≤ 1.3.
- **Scan throughput vs batch size**: `rhjax.scan.batched(shell_point_fn(model))` — the `rhjax scan` batch
  (points one after another as a continuation, or as a plain `lax.map` on a checkout without one) — over
  B pressure ratios in 1.2…2.4 (E ratio 0.7), points per second, warm, each call after `POOL.clear()`.
- **Threshold search** at E ratio 0.7: `threshold_pressure` (safeguarded Newton with implicit gradients) vs
  `bisection` on [1, 4] to the same xtol: forward solves, time, agreement; `threshold_curve` over a few
  E ratios (warm starts + tangent predictor): solves and time per curve point. Timed after a first threshold
  search that pays the compiles.

Run it from another checkout's tree (`PYTHONPATH=<checkout> python benchmarks/gradients_scans.py`) to measure
that version with the same script. Full: `wall_model(h=1)` (the scene default); quick: `h=4`.
"""

from __future__ import annotations

import time
from pathlib import Path

import _common
from _common import Results, log, parse_args, timeit

import jax  # noqa: E402
import numpy as np  # noqa: E402

from rhjax.wall import wall_model  # noqa: E402
from rhjax.threshold import bisection, threshold_curve, threshold_pressure  # noqa: E402


def config(quick):
    if quick:
        return dict(h=4.0, batches=[1, 2, 4, 8], repeats=3, xtol=1e-6, curve=[0.6, 0.7])
    return dict(h=1.0, batches=[1, 2, 4, 8], repeats=3, xtol=1e-8, curve=[0.5, 0.6, 0.7, 0.8])


def main():
    import rhjax
    from rhjax.linalg.sparse import POOL
    from rhjax.scan import batched
    from rhjax.wall import shell_point_fn

    args = parse_args(__doc__.splitlines()[0])
    R = Results("gradients_scans", quick=args.quick, out=args.out)
    C = config(args.quick)
    R["config"] = C
    R["rhjax_tree"] = str(Path(rhjax.__file__).resolve().parents[1])
    log(f"load {R['machine']['loadavg']}")
    tic = time.perf_counter()
    model = wall_model(h=C["h"])
    R["model_build_s"] = time.perf_counter() - tic
    nudge = iter(range(1, 10_000))

    def theta():  # the load moved by 1e-9 per call: no factorisation found kept from an earlier call
        return model.params(E_ratio=0.7, P_ratio=1.5 + 1e-9 * next(nudge))

    tf = timeit(lambda: model.alignment_value(theta())[0], repeats=C["repeats"])
    tg = timeit(lambda: model.alignment_and_grad(theta())[:2], repeats=C["repeats"])
    a_f = float(tf.pop("value"))
    a_g, g = tg.pop("value")
    grad = dict(forward_s=tf["min_s"], forward_first_call_s=tf["first_s"], value_and_grad_s=tg["min_s"],
                value_and_grad_first_call_s=tg["first_s"], alignment=a_f, dA_dP=float(g.P_ratio),
                dA_dE=float(g.E_ratio), value_and_grad_over_forward=tg["min_s"] / tf["min_s"])
    R["gradient"] = grad
    log("  ", grad)

    point = shell_point_fn(model)
    fn = batched(point, shard=False)
    scan = []
    for B in C["batches"]:
        pts = {"E_ratio": np.full(B, 0.7), "P_ratio": np.linspace(1.2, 2.4, B)}

        def run():
            POOL.clear()
            return jax.block_until_ready(fn(pts))

        t = timeit(run, repeats=C["repeats"], warmup=0)
        out = t.pop("value")
        scan.append(dict(batch=B, s=t["min_s"], points_per_s=B / t["min_s"], first_call_s=t["first_s"],
                         continuation=hasattr(point, "continued"),
                         tangents=np.asarray(out.get("tangents", np.full(B, -1))).astype(int).tolist(),
                         converged=int(np.sum(np.asarray(out["converged"])))))
        log("  ", scan[-1])
    for r in scan:
        r["points_per_s_over_B1"] = r["points_per_s"] / scan[0]["points_per_s"]
    R["scan_batch"] = scan

    thr = {}
    threshold_pressure(0.7, model=model, xtol=C["xtol"])  # compiles (or loads) the forward and gradient programs
    r_n = threshold_pressure(0.7, model=model, xtol=C["xtol"])
    thr["newton"] = dict(P_star=r_n.value, forward_solves=r_n.forward_solves, wall_s=r_n.wall_time,
                         converged=r_n.converged, residual=r_n.residual)
    r_b = bisection(0.7, model=model, bracket=(1.0, 4.0), xtol=C["xtol"])
    thr["bisection"] = dict(P_star=r_b.value, forward_solves=r_b.forward_solves, wall_s=r_b.wall_time,
                            converged=r_b.converged, residual=r_b.residual)
    thr["agreement"] = abs(thr["newton"]["P_star"] - thr["bisection"]["P_star"])
    thr["time_ratio_bisection_over_newton"] = thr["bisection"]["wall_s"] / thr["newton"]["wall_s"]
    cur = threshold_curve(C["curve"], model=model, xtol=C["xtol"])
    n = len(C["curve"])
    thr["curve"] = dict(E_ratio=C["curve"], P_star=cur["P_star"], forward_solves=cur["forward_solves"],
                        converged=cur["converged"], wall_s=cur["wall_time"], s_per_point=cur["wall_time"] / n,
                        solves_per_point=float(np.mean(cur["forward_solves"])))
    R["threshold"] = thr
    log("  ", thr)
    R["targets"] = dict(value_and_grad_over_forward=dict(value=grad["value_and_grad_over_forward"], target="<= 1.3",
                                                         met=grad["value_and_grad_over_forward"] <= 1.3))
    path = R.write()
    log(f"wrote {path}  ({R['script_wall_s']:.1f} s)")


if __name__ == "__main__":
    main()
