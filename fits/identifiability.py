"""Identifiability map: where can softening and extra pressure be told apart from MT orientations alone?

On a grid of true (E ratio, P ratio) (radius R₀ = 2.5 µm), the Jacobian of the orientation residuals
(`orientation_fit.jacobian`, reverse mode through the wall's implicit adjoint) at the noise-free truth gives the
expected error bars of the orientation fit at a jitter of `--jitter` degrees: the sandwich standard errors of
log(E ratio, P ratio, R) and the correlation ρ(E, P) (`orientation_fit.error_bars`), with the radius fitted
too ("R free") and with it known ("R known"), for the full window and with 30 % of the annulus missing (one
sector). No noise is drawn: these are the Fisher-information predictions, checked against noise replicates
at (0.7, 2.0) in `orientation_fit.py`. The trade-off curve P*(E) of `fits/results/threshold_curve.h5` (the
pressure at which the stress beside the patch is as radial as in a uniform wall) is drawn over the map.

    python fits/identifiability.py [--quick] [--jitter 10] [--out DIR]

writes `identifiability.h5` / `.png` and a `RESULT {json}` line.
"""

from __future__ import annotations

import time
from pathlib import Path

import _fits_common as _common  # noqa: F401
import numpy as np
import orientation_fit as of

from rhjax.errors import ConvergenceError

E_GRID = (0.5, 0.6, 0.7, 0.8, 0.9)
P_GRID = (1.0, 1.5, 2.0, 2.5, 3.0)


def point(model, pix, E, P, jitter_deg, sector_mask):
    """Expected error bars at the truth (E, P, R₀): dict of `se`, `corr`, `eigvecs` for the four cases."""
    z = np.log([E, P, model.R0])
    q = of.true_field(model, pix, (E, P, model.R0))
    angle = 0.5 * np.arctan2(q[:, 1], q[:, 0])
    ones = np.ones(angle.size)
    r, J, w, _ = of.jacobian(model, pix, z, angle, ones)
    out = {}
    for name, mask in (("full", ones), ("missing", sector_mask)):
        Jm = J * mask[:, None]
        for rname, cols in (("Rfree", [0, 1, 2]), ("Rknown", [0, 1])):
            eb = of.error_bars(Jm[:, cols], r * mask, w, mask, jitter_deg)
            out[f"{name}_{rname}"] = eb
    return out


def _threshold_curves():
    path = Path(__file__).resolve().parent / "results" / "threshold_curve.h5"
    try:
        import h5py  # noqa: PLC0415

        with h5py.File(path, "r") as f:
            return {g: (f[g]["E_ratio"][()], f[g]["P_star"][()]) for g in ("level_uniform", "level_0.0") if g in f}
    except (OSError, KeyError):
        return {}


def _plot(path, E, P, res, curves, jitter):
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(1, 3, figsize=(14, 4.4))
    panels = ((np.abs(res["missing_Rfree"]["rho_EP"]), "|correlation| of E and P estimates", "magma_r", (0, 1)),
              (100 * res["missing_Rfree"]["se"][..., 0], "error bar of E ratio (%, 1σ)", "viridis", None),
              (100 * res["missing_Rfree"]["se"][..., 1], "error bar of P ratio (%, 1σ)", "viridis", None))
    for a, (val, title, cmap, lim) in zip(ax, panels):
        kw = {"vmin": lim[0], "vmax": lim[1]} if lim else {}
        m = a.pcolormesh(E, P, val.T, cmap=cmap, shading="nearest", **kw)
        fig.colorbar(m, ax=a)
        for i, e in enumerate(E):
            for j, p in enumerate(P):
                a.text(e, p, f"{val[i, j]:.2f}" if lim else f"{val[i, j]:.0f}", ha="center", va="center", fontsize=7,
                       color="w" if (lim and val[i, j] > 0.6) else "k")
        for g, ls in (("level_uniform", "-"), ("level_0.0", "--")):
            if g in curves:
                a.plot(*curves[g], "c" + ls, lw=2,
                       label={"level_uniform": "P*(E): as radial as a uniform wall",
                              "level_0.0": "P*(E): isotropic beside the patch"}[g])
        a.plot(0.7, 2.0, "r*", ms=10, label="truth of the fit test")
        a.set_xlim(E[0] - 0.05, E[-1] + 0.05)
        a.set_ylim(P[0] - 0.25, P[-1] + 0.25)
        a.set_xlabel("patch / wall stiffness (E ratio; < 1 = softer)")
        a.set_ylabel("patch / wall turgor (P ratio)")
        a.set_title(title, fontsize=10)
    ax[0].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"Telling softening from extra pressure with microtubule angles alone ({jitter:g}° jitter, "
                 "30 % of the annulus missing, radius fitted too)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    from rhjax.io import atomic_h5  # noqa: PLC0415

    args = of.study_parser(__doc__).parse_args()
    out = _common.out_dir(args)
    t0 = time.perf_counter()
    h, model, pix = of.study_wall(args.quick)
    inside = np.mod(pix.phi - 0.25 * np.pi, 2 * np.pi) < args.missing * 2 * np.pi
    sector = np.where((pix.r > 0) & inside, 0.0, 1.0)
    E, P = np.array(E_GRID), np.array(P_GRID)
    cases = ("full_Rfree", "full_Rknown", "missing_Rfree", "missing_Rknown")
    res = {c: {"se": np.full((E.size, P.size, 3), np.nan), "rho_EP": np.full((E.size, P.size), np.nan),
               "degenerate": np.full((E.size, P.size, 3), np.nan)} for c in cases}
    for i, e in enumerate(E):
        for j, pp in enumerate(P):
            try:
                pt = point(model, pix, e, pp, args.jitter, sector)
            except ConvergenceError as exc:
                print(f"  E {e} P {pp}: not converged ({exc})")
                continue
            for c in cases:
                k = pt[c]["se"].size
                res[c]["se"][i, j, :k] = pt[c]["se"]
                res[c]["rho_EP"][i, j] = pt[c]["corr"][0, 1]
                res[c]["degenerate"][i, j, :k] = pt[c]["eigvecs"][:, 0]
            m = pt["missing_Rfree"]
            print(f"  E {e:.2f} P {pp:.2f}: se(log E, log P, log R) {np.round(m['se'], 3)}  ρ_EP {m['corr'][0, 1]:+.3f}  "
                  f"(R known {pt['missing_Rknown']['corr'][0, 1]:+.3f})  degenerate {np.round(m['eigvecs'][:, 0], 3)}")
    wall = time.perf_counter() - t0
    curves = _threshold_curves()
    with atomic_h5(out / "identifiability.h5") as f:
        f.attrs["kind"] = "identifiability"
        f.attrs["h"] = h
        f.attrs["jitter_deg"] = args.jitter
        f.attrs["radius"] = model.R0
        f.attrs["wall_time_s"] = wall
        f.attrs["note"] = ("expected sandwich standard errors of log(E_ratio, P_ratio, R) of the orientation fit "
                           "(orientation_fit.py) at the noise-free truth; 'missing' = 30 % sector of the annulus "
                           "removed; 'Rknown' = radius not fitted (2 columns used)")
        f["E_ratio"] = E
        f["P_ratio"] = P
        for c in cases:
            g = f.create_group(c)
            for k, v in res[c].items():
                g[k] = v
    _plot(out / "identifiability.png", E, P, res, curves, args.jitter)
    m = res["missing_Rfree"]
    _common.report({"E_ratio": E.tolist(), "P_ratio": P.tolist(), "rho_EP": m["rho_EP"].tolist(),
                    "se_logE": m["se"][..., 0].tolist(), "se_logP": m["se"][..., 1].tolist(),
                    "rho_EP_Rknown": res["missing_Rknown"]["rho_EP"].tolist(), "wall_time": wall})


if __name__ == "__main__":
    main()
