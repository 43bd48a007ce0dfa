"""Implicit gradients, batched scans and threshold search on the differentiable wall (rhjax.wall).

    python benchmarks/gradients_scans.py [--quick] [--out DIR]

- **Gradient cost**: `jax.value_and_grad` of `WallModel.alignment` (one forward Newton + one transposed
  sparse solve + one vjp of the residual) vs the forward `alignment` alone, both jitted, same start;
  reported as `(value_and_grad − forward) / forward` (target < 0.3). Compile times separately.
- **Scan throughput vs batch size**: `jax.vmap` of the forward alignment over P_ratio, points per second.
  The linear solves are a host callback executed serially (implicit.py docstring), so a batch costs
  ≈ B × the slowest member's Newton steps in factorisations.
- **Devices**: not measured here: the solve is a host `pure_callback`, which serialises across CPU devices
  (research/jax-notes.md §5); the multi-device path (`rhjax.scan.batched`, NamedSharding) would need one
  process per device count (`XLA_FLAGS=--xla_force_host_platform_device_count=N`) and a fresh ~40 s compile
  each. Recorded as not measured.
- **Threshold search** at E_ratio 0.7: `threshold_pressure` (safeguarded Newton with implicit gradients) vs
  `bisection` on [1, 4] to the same xtol: forward solves, time, agreement; `threshold_curve` over a few
  E ratios: solves and time per curve point.

Full: `wall_model(h=1)` (the scene default); quick: `h=4`.
"""

from __future__ import annotations

import time

import _common
from _common import Results, log, parse_args, timeit

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

from rhjax.wall import wall_model  # noqa: E402
from rhjax.threshold import bisection, threshold_curve, threshold_pressure  # noqa: E402


def config(quick):
    if quick:
        return dict(h=4.0, batches=[2], repeats=2, xtol=1e-6, curve=[0.6, 0.7])
    return dict(h=1.0, batches=[1, 2, 4, 8], repeats=3, xtol=1e-8, curve=[0.5, 0.6, 0.7, 0.8])


def main():
    args = parse_args(__doc__.splitlines()[0])
    R = Results("gradients_scans", quick=args.quick, out=args.out)
    C = config(args.quick)
    R["config"] = C
    log(f"load {R['machine']['loadavg']}")
    tic = time.perf_counter()
    model = wall_model(h=C["h"])
    R["model_build_s"] = time.perf_counter() - tic
    theta = model.params(E_ratio=0.7, P_ratio=1.5)
    u0 = eqx.filter_jit(model.initial_guess)(theta)

    fwd = jax.jit(lambda th, u: model.alignment(th, u)[0])
    vg = jax.jit(jax.value_and_grad(lambda th, u: model.alignment(th, u)[0]))
    tf = timeit(lambda: fwd(theta, u0), repeats=C["repeats"])
    a_f = float(tf.pop("value"))
    tg = timeit(lambda: vg(theta, u0), repeats=C["repeats"])
    a_g, g = tg.pop("value")
    grad = dict(forward_s=tf["min_s"], forward_compile_s=tf["first_s"] - tf["min_s"],
                value_and_grad_s=tg["min_s"], value_and_grad_compile_s=tg["first_s"] - tg["min_s"],
                alignment=a_f, same_value=abs(a_f - float(a_g)),
                dA_dP=float(g.P_ratio), dA_dE=float(g.E_ratio))
    grad["gradient_over_forward"] = (tg["min_s"] - tf["min_s"]) / tf["min_s"]
    R["gradient"] = grad
    log("  ", grad)

    # scan throughput vs batch size
    scan = []
    for B in C["batches"]:
        Ps = np.linspace(1.2, 1.8, B)
        f = jax.jit(jax.vmap(lambda p: model.alignment(theta.replace(P_ratio=p), u0)[0]))
        t = timeit(lambda: f(Ps), repeats=max(1, C["repeats"] - 1), warmup=0)
        t.pop("value")
        scan.append(dict(batch=B, s=t["min_s"], points_per_s=B / t["min_s"], compile_s=t["first_s"] - t["min_s"]))
        log("  ", scan[-1])
    for r in scan:
        r["speedup_per_point_vs_B1"] = r["points_per_s"] / scan[0]["points_per_s"]
    R["scan_batch"] = scan
    R["devices"] = dict(measured=False, reason=(
        "the shell solve is a host pure_callback (SuperLU), which serialises across CPU devices "
        "(jax-notes §5); a per-device-count process would also recompile (~40 s each here)"))

    # threshold search
    thr = {}
    try:
        r_n = threshold_pressure(0.7, model=model, xtol=C["xtol"])
        thr["newton"] = dict(P_star=r_n.value, forward_solves=r_n.forward_solves, wall_s=r_n.wall_time,
                             converged=r_n.converged, residual=r_n.residual)
    except Exception as exc:  # noqa: BLE001
        thr["newton"] = dict(status=type(exc).__name__, message=str(exc)[:200])
    try:
        r_b = bisection(0.7, model=model, bracket=(1.0, 4.0), xtol=C["xtol"])
        thr["bisection"] = dict(P_star=r_b.value, forward_solves=r_b.forward_solves, wall_s=r_b.wall_time,
                                converged=r_b.converged, residual=r_b.residual)
    except Exception as exc:  # noqa: BLE001
        thr["bisection"] = dict(status=type(exc).__name__, message=str(exc)[:200])
    if "P_star" in thr["newton"] and "P_star" in thr["bisection"]:
        thr["agreement"] = abs(thr["newton"]["P_star"] - thr["bisection"]["P_star"])
        thr["time_ratio_bisection_over_newton"] = thr["bisection"]["wall_s"] / thr["newton"]["wall_s"]
    try:
        cur = threshold_curve(C["curve"], model=model, xtol=C["xtol"])
        n = len(C["curve"])
        thr["curve"] = dict(E_ratio=C["curve"], P_star=cur["P_star"], forward_solves=cur["forward_solves"],
                            converged=cur["converged"], wall_s=cur["wall_time"],
                            s_per_point=cur["wall_time"] / n,
                            solves_per_point=float(np.mean(cur["forward_solves"])))
    except Exception as exc:  # noqa: BLE001
        thr["curve"] = dict(status=type(exc).__name__, message=str(exc)[:200])
    R["threshold"] = thr
    log("  ", thr)
    R["targets"] = dict(gradient_under_0p3_forward=dict(value=grad["gradient_over_forward"], target="< 0.3",
                                                        met=grad["gradient_over_forward"] < 0.3),
                        near_linear_device_speedup=dict(value=None, target="~N", met=None, note="not measured"))
    path = R.write()
    log(f"wrote {path}  ({R['script_wall_s']:.1f} s)")


if __name__ == "__main__":
    main()
