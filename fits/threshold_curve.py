"""Trade-off curve P*(E_ratio): pressure ratio a softened patch needs before the stress around it turns radial.

For E ratios from 0.5 to 1.0, the patch/background turgor ratio P* where the radial alignment (rhjax.analysis.alignment)
reaches the uniform wall's value (level "uniform") and 0 (isotropic), by safeguarded Newton with implicit
gradients continued along the curve (rhjax.threshold). Writes threshold_curve.h5 and threshold_curve.png.

    python fits/threshold_curve.py [--quick]
"""

import time

import _fits_common as _common  # noqa: F401  (path, env, float64)
import numpy as np

from rhjax.wall import wall_model
from rhjax.io import atomic_h5
from rhjax.threshold import bisection, threshold_curve


def main():
    args = _common.parser(__doc__).parse_args()
    out = _common.out_dir(args)
    h = 4.0 if args.quick else 1.5
    E = np.array([0.6, 0.8, 1.0]) if args.quick else np.linspace(0.5, 1.0, 11)
    model = wall_model(h=h)
    print(f"mesh h={h}: {model.system.n_free} free dofs")
    t0 = time.perf_counter()
    curves = {}
    for level in ("uniform", 0.0):
        # continue from the stiff end (E=1: P*=1 for the uniform level) towards softer patches
        c = threshold_curve(E[::-1], model=model, level=level, P0=1.0 if level == "uniform" else 2.0, progress=True)
        curves[str(level)] = {k: (v[::-1] if isinstance(v, np.ndarray) else v) for k, v in c.items()}
        print(f"level {level} ({c['level']:.5g}): solves per point {c['forward_solves'][::-1].tolist()}")
    ref = bisection(0.8, model=model, level="uniform", bracket=(1.0, 4.0), xtol=1e-9)
    i08 = int(np.argmin(np.abs(E - 0.8)))
    cu = curves["uniform"]
    print(f"check at E_ratio 0.8: newton P* {cu['P_star'][i08]:.10f} ({cu['forward_solves'][i08]} solves), "
          f"bisection {ref.value:.10f} ({ref.forward_solves} solves)")
    wall = time.perf_counter() - t0
    path = out / "threshold_curve.h5"
    with atomic_h5(path) as f:
        f.attrs["kind"] = "threshold_curve"
        f.attrs["h"] = h
        f.attrs["n_free_dofs"] = model.system.n_free
        f.attrs["ratio_of"] = model.ratio_of
        f.attrs["wall_time_s"] = wall
        for lev, c in curves.items():
            g = f.create_group(f"level_{lev}")
            g.attrs["level"] = c["level"]
            for k in ("E_ratio", "P_star", "residual", "slope", "dP_dE", "forward_solves", "converged"):
                g[k] = np.asarray(c[k])
        f["bisection_check"] = np.array([0.8, ref.value, ref.forward_solves])
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    for lev, c in curves.items():
        lab = f"alignment = uniform wall ({c['level']:.3g})" if lev == "uniform" else "alignment = 0"
        ax.plot(c["E_ratio"], c["P_star"], "o-", label=lab)
    ax.axhline(2.0, color="0.6", ls=":", label="paper: 0.4/0.2 MPa")
    ax.set_xlabel("E ratio (patch / wall)")
    ax.set_ylabel("threshold turgor ratio P*")
    ax.set_title(f"radial-stress threshold (h={h:g} µm, {model.system.n_free} dofs)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "threshold_curve.png", dpi=120)
    print(f"wrote {path} and {out / 'threshold_curve.png'} ({wall:.1f} s)")
    _common.report({"E_ratio": E.tolist(), "P_star_uniform": cu["P_star"].tolist(),
                    "P_star_zero": curves["0.0"]["P_star"].tolist(),
                    "solves_uniform": cu["forward_solves"].tolist(), "bisection_P_star_0.8": ref.value,
                    "bisection_solves": ref.forward_solves, "wall_time": wall})


if __name__ == "__main__":
    main()
