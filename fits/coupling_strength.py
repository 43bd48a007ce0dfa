"""Coupling strength for a radial pattern: the P_ratio a ROP-softened wall (coupled-soft, E_ratio 0.7) needs so
that the stress around the ROP patch becomes radial.

The chain auxin → ROP → wall (rhjax.coupled) gives the alignment a(P_ratio) about the patch the ROP model finds;
Newton on a(P) − level with the implicit end-to-end gradient da/dP (ROP custom_root + shell adjoint), safeguarded
by a bracket (bisection step when Newton leaves it). Level: "uniform" (the uniform wall's alignment on the same
annulus, default) or a number. Writes coupling_strength.h5 and coupling_strength.png.

    python fits/coupling_strength.py [--quick] [--E-ratio 0.7] [--level uniform]
"""

import time

import _common  # noqa: F401  (path, env, float64)
import numpy as np

from rhjax.coupled import CoupledParams, coupled_model
from rhjax.io import atomic_h5


def main():
    p = _common.parser(__doc__)
    p.add_argument("--E-ratio", type=float, default=0.7)
    p.add_argument("--level", default="uniform")
    args = p.parse_args()
    out = _common.out_dir(args)
    h, grading = (4.0, 2.0) if args.quick else (3.0, 1.5)
    t0 = time.perf_counter()
    model = coupled_model(h, grading)
    base = CoupledParams(E_ratio=args.E_ratio)
    a_uni = model.value_and_grad(base.replace(E_ratio=1.0, P_ratio=1.0))[0]
    level = a_uni if args.level == "uniform" else float(args.level)
    print(f"wall mesh h={h}: {model.system.n_free} dofs; level {level:.6f} ({args.level})")
    lo, hi = 1.0, 4.0
    P, hist = 1.5, []
    for it in range(30):
        a, g, o = model.value_and_grad(base.replace(P_ratio=P))
        f, df = a - level, float(g.P_ratio)
        hist.append((P, a, df))
        print(f"  it {it}: P_ratio {P:.10f}  a {a:+.8f}  da/dP {df:+.6f}")
        if abs(f) < 1e-10:
            break
        if f < 0:
            lo = P
        else:
            hi = P
        Pn = P - f / df if df != 0 else 0.5 * (lo + hi)
        P = Pn if lo < Pn < hi else 0.5 * (lo + hi)
    converged = abs(hist[-1][1] - level) < 1e-8
    wall = time.perf_counter() - t0
    ps = np.linspace(1.0, max(2.5, 1.2 * P), 7 if args.quick else 13)
    curve = np.array([model.value_and_grad(base.replace(P_ratio=float(x)))[0] for x in ps])
    path = out / "coupling_strength.h5"
    hist = np.array(hist)
    with atomic_h5(path) as f:
        f.attrs["kind"] = "coupling_strength"
        f.attrs["h"] = h
        f.attrs["E_ratio"] = args.E_ratio
        f.attrs["level"] = level
        f.attrs["level_kind"] = str(args.level)
        f.attrs["P_star"] = P
        f.attrs["converged"] = bool(converged)
        f.attrs["patch_radius_um"] = float(o.radius)
        f.attrs["wall_time_s"] = wall
        f.create_dataset("newton/P_ratio", data=hist[:, 0])
        f.create_dataset("newton/alignment", data=hist[:, 1])
        f.create_dataset("newton/dalignment_dP", data=hist[:, 2])
        f.create_dataset("curve/P_ratio", data=ps)
        f.create_dataset("curve/alignment", data=curve)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    ax.plot(ps, curve, "o-", label=f"coupled, E_ratio {args.E_ratio:g}")
    ax.axhline(level, color="k", ls="--", lw=0.8, label=f"level ({args.level})")
    ax.plot([P], [level], "r*", ms=12, label=f"P* = {P:.4f}")
    ax.set_xlabel("P_ratio (turgor where ROP is active / background)")
    ax.set_ylabel("radial alignment about the ROP patch")
    ax.legend(fontsize=8)
    fig.savefig(path.with_suffix(".png"), dpi=120)
    plt.close(fig)
    _common.report({"P_star": P, "level": level, "iterations": len(hist), "converged": converged,
                    "wall_time_s": wall, "h5": str(path)})


if __name__ == "__main__":
    main()
