"""Fit a smooth modulus map to a microtubule-orientation field, with pointwise error bars.

The patch fit (`orientation_fit.py`) assumes the shape of the answer: a circular patch with one E ratio. Here
the modulus is a field. The loads (turgor, the patch's pressure ratio and radius) are taken as known, and the
modulus of every triangle is

    E_e = E_wall · exp(Σ_k c_k φ_k(x_e)),     φ_k(x) = exp(−|x − x_k|² / 2ℓ²),

Gaussian bumps on a square grid of `spacing` (default R₀) within the pixel window (3R₀), ℓ = 0.75 × spacing:
beyond the window every bump has decayed and E = E_wall. The start c = 0 is a uniform wall. The data are
those of `orientation_fit.py` (1 µm pixels within 3R₀, Gaussian angle jitter, a missing sector), made from
the *sharp* truth patch (E ratio 0.7, P ratio 2.0, R 2.5 µm).

**Fit.** The same nematic residuals r (`orientation_fit.residuals`) plus a ridge prior: minimise
`Σ r² + α Σ c²` by `orientation_fit.fit_lm(param=ModulusMap(...), prior=α)`, with the exact Jacobian ∂r/∂c
through the implicit adjoint of the shell Newton (reverse mode: one factorisation for all rows); α = 0.1 by
default (a bump amplitude of ~1 costs as much as ~0.1 of misfit, whose noise floor is ≈ v · Σ 2w).

**Error bars.** The sandwich of `orientation_fit.error_bars` with `H = JᵀJ + αI`: the spread of this
(penalised, hence smoothed and slightly shrunk) estimator over jitter; pointwise `se(x) = √(φ(x)ᵀ C φ(x))`.
`--replicates N` checks them: the pointwise spread of N fits (seeds seed…) against their mean SE, and how often
a replicate's 2 SE holds the fit to the jitter-free field (the estimator's own aim; `replicate_spread`).

**What the map is compared with.** A smooth basis cannot make a sharp edge, so the fit is judged against the
truth *projected* onto the basis (area-weighted least squares of log(E_true/E_wall) over the triangles within
the window): the best map this basis holds. Reported: its value and the fit's at the patch centre, the fit's
mean in the patch (r < R) and in the ring 1.5R < r < 3R, and the RMS difference fit − projection.

    python fits/modulus_map.py [--quick] [--jitter 10] [--spacing 2.5] [--prior 0.1] [--replicates N] [--out DIR]

writes `modulus_map.h5` / `.png` and a `RESULT {json}` line.
"""

from __future__ import annotations

import time

import _common  # noqa: F401  (path, float64)
import jax.numpy as jnp
import numpy as np

import orientation_fit as of
from rhjax.wall import WallModel

__all__ = ["bump_basis", "fit_map", "projected_truth"]


def bump_basis(model: WallModel, spacing: float, window: float = 3.0, width: float = 0.75):
    """Host: `(Phi (T, K), centres (K, 2))` of the Gaussian bumps (module docstring) at the triangle centroids."""
    c0 = np.asarray(model.mesh.patch_center, float)
    reach = window * model.R0
    k = np.arange(-np.floor(reach / spacing), np.floor(reach / spacing) + 1) * spacing
    grid = np.stack(np.meshgrid(k, k, indexing="ij"), -1).reshape(-1, 2)
    centres = grid[np.hypot(*grid.T) <= reach + 1e-9] + c0
    cen = np.asarray(model.mesh.centroids)
    d2 = ((cen[:, None, :] - centres[None]) ** 2).sum(-1)
    return np.exp(-d2 / (2 * (width * spacing) ** 2)), centres


def projected_truth(model: WallModel, truth_theta, Phi, window: float = 3.0):
    """Host: `(c*, log_true (T,))`: the truth's log(E/E_wall) and its area-weighted least-squares coefficients on
    `Phi` over the triangles within `window`·R₀ (a 1e-8 ridge for the far bumps)."""
    E = np.asarray(model.shell_params(truth_theta).E, float)
    log_true = np.log(E / float(truth_theta.E))
    cen = np.asarray(model.mesh.centroids)
    inside = np.hypot(*(cen - np.asarray(model.mesh.patch_center)).T) <= window * model.R0
    a = np.sqrt(np.asarray(model.system.geom.area))[inside]
    A = Phi[inside] * a[:, None]
    c = np.linalg.solve(A.T @ A + 1e-8 * np.eye(Phi.shape[1]), A.T @ (log_true[inside] * a))
    return c, log_true


def fit_map(model, pix, angle, mask, theta, Phi, *, prior: float = 0.1, jitter_deg: float = 10.0,
            se_tol: float = 0.05, max_iter: int = 30):
    """The modulus-map fit (module docstring): `fit_lm` result dict plus `se_coef`, `cov` and the pointwise map
    `log_modulus (T,)` and its `se_map (T,)`."""
    param = of.ModulusMap(theta.replace(E_ratio=jnp.asarray(1.0)), jnp.asarray(Phi))
    fit = of.fit_lm(model, pix, angle, mask, np.zeros(Phi.shape[1]), jitter_deg=jitter_deg, se_tol=se_tol,
                    max_iter=max_iter, param=param, prior=prior)
    eb = of.error_bars(fit["J"], fit["r"], fit["w"], mask, jitter_deg, prior)
    fit.update(se_coef=eb["se"], cov=eb["cov"], jitter_hat_deg=eb["jitter_hat_deg"], log_modulus=Phi @ fit["z"],
               se_map=np.sqrt(np.einsum("ek,kl,el->e", Phi, eb["cov"], Phi)))
    return fit


def summarise(model, fit, log_true, c_star, Phi, R):
    """The numbers of the module docstring (log E / E_wall; patch r < R, ring 1.5R < r < 3R, window r ≤ 3R)."""
    r = np.hypot(*(np.asarray(model.mesh.centroids) - np.asarray(model.mesh.patch_center)).T)
    patch, ring, win, centre = r < R, (r > 1.5 * R) & (r < 3 * R), r <= 3 * R, int(np.argmin(r))
    area = np.asarray(model.system.geom.area)
    lm, proj = fit["log_modulus"], Phi @ c_star
    mean = lambda v, m: float(np.sum(area[m] * v[m]) / np.sum(area[m]))  # noqa: E731
    return {
        "centre_fit": float(lm[centre]), "centre_se": float(fit["se_map"][centre]),
        "centre_projected_truth": float(proj[centre]), "centre_truth": float(log_true[centre]),
        "patch_mean_fit": mean(lm, patch), "patch_mean_truth": mean(log_true, patch),
        "ring_mean_fit": mean(lm, ring), "ring_mean_se": mean(fit["se_map"], ring),
        "rms_fit_minus_projection": float(np.sqrt(mean((lm - proj) ** 2, win))),
        "rms_projection": float(np.sqrt(mean(proj**2, win))),
        "misfit": fit["misfit"], "iterations": fit["iterations"], "jacobian_evals": fit["jacobian_evals"],
        "coefficients": int(Phi.shape[1]), "jitter_hat_deg": fit["jitter_hat_deg"],
    }


def replicate_spread(model, fits, target, R):
    """Host: are the map's error bars honest? Over noise replicates `fits` (`fit_map` results), the pointwise
    spread (SD over replicates) of the fitted log E against the mean reported SE, as area-weighted RMS over
    the patch (r < R), the ring (1.5R < r < 3R) and the window (r ≤ 3R), and at the patch centre; and how
    often the noise-free fit `target` (the penalised estimator's own aim: shrunk by the prior, smoothed by the
    basis) lies within a replicate's 2 SE at the centre and, on average, over the window."""
    r = np.hypot(*(np.asarray(model.mesh.centroids) - np.asarray(model.mesh.patch_center)).T)
    regions = {"patch": r < R, "ring": (r > 1.5 * R) & (r < 3 * R), "window": r <= 3 * R}
    centre = int(np.argmin(r))
    area = np.asarray(model.system.geom.area)
    L = np.array([f["log_modulus"] for f in fits])
    SE = np.array([f["se_map"] for f in fits])
    spread, se = L.std(axis=0, ddof=1), SE.mean(axis=0)
    rms = lambda v, m: float(np.sqrt(np.sum(area[m] * v[m] ** 2) / np.sum(area[m])))  # noqa: E731
    inside = np.abs(L - target["log_modulus"]) <= 2 * SE
    out = {"replicates": len(fits), "centre_spread": float(spread[centre]), "centre_mean_se": float(se[centre]),
           "centre_se_over_spread": float(se[centre] / spread[centre]),
           "centre_target_within_2se": int(inside[:, centre].sum()),
           "window_target_within_2se_fraction": float(np.sum(area[regions["window"]] * inside[:, regions["window"]])
                                                      / (len(fits) * np.sum(area[regions["window"]])))}
    for name, m in regions.items():
        out[f"{name}_rms_spread"], out[f"{name}_rms_se"] = rms(spread, m), rms(se, m)
        out[f"{name}_se_over_spread"] = out[f"{name}_rms_se"] / out[f"{name}_rms_spread"]
    return out


def _plot(path, model, fit, log_true, proj, centres):
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    from matplotlib.tri import Triangulation  # noqa: PLC0415

    nodes, tris = np.asarray(model.mesh.nodes), np.asarray(model.mesh.triangles)
    tri = Triangulation(nodes[:, 0], nodes[:, 1], tris)
    c0, R = np.asarray(model.mesh.patch_center), model.R0
    panels = [("truth (sharp patch)", np.exp(log_true)), ("truth on the basis", np.exp(proj)),
              ("fitted map", np.exp(fit["log_modulus"])), ("SE of the fitted log E", fit["se_map"])]
    fig, axes = plt.subplots(1, 4, figsize=(15, 4), constrained_layout=True)
    for ax, (title, v) in zip(axes, panels):
        se = title.startswith("SE of")
        pc = ax.tripcolor(tri, facecolors=v, cmap="viridis" if se else "RdBu",
                          **({} if se else dict(vmin=0.6, vmax=1.4)))
        ax.add_patch(plt.Circle(c0, R, fill=False, ls="--", color="k", lw=0.8))
        if title == "fitted map":
            ax.plot(*centres.T, "k.", ms=2)
        ax.set(xlim=(c0[0] - 3.2 * R, c0[0] + 3.2 * R), ylim=(c0[1] - 3.2 * R, c0[1] + 3.2 * R), aspect="equal",
               title=title, xlabel="x (µm)")
        fig.colorbar(pc, ax=ax, shrink=0.8, label="SE of log E" if se else "E / E_wall")
    axes[0].set_ylabel("y (µm)")
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main():
    from rhjax.io import atomic_h5  # noqa: PLC0415

    p = of.study_parser(__doc__)
    p.add_argument("--spacing", type=float, default=None, help="bump spacing in µm (default R0)")
    p.add_argument("--prior", type=float, default=0.1, help="ridge α on the bump coefficients")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--replicates", type=int, default=1,
                   help="noise replicates (seeds seed, seed + 1, …): >1 also checks the map's error bars against "
                        "their spread (a noise-free fit is the reference)")
    args = p.parse_args()
    out = _common.out_dir(args)
    truth = of.TRUTH
    t0 = time.perf_counter()
    h, model, pix = of.study_wall(args.quick)
    theta = of.theta_of(model, jnp.log(jnp.asarray(truth)))
    Phi, centres = bump_basis(model, args.spacing or model.R0)
    c_star, log_true = projected_truth(model, theta, Phi)
    q = of.true_field(model, pix, truth)
    data = lambda seed, jitter: of.synthetic(q, pix, np.random.default_rng(seed), jitter_deg=jitter,  # noqa: E731
                                             missing=args.missing, sector_start=0.25 * np.pi)
    angle, mask = data(args.seed, args.jitter)
    print(f"mesh h={h}: {model.system.n_free} dofs; {int(mask.sum())} of {mask.size} pixels present; "
          f"{Phi.shape[1]} bumps (spacing {args.spacing or model.R0:g} µm); jitter {args.jitter}°, prior {args.prior}")
    fits = []
    for k in range(args.replicates):
        seed = args.seed + k
        t1 = time.perf_counter()
        a_k, m_k = (angle, mask) if k == 0 else data(seed, args.jitter)
        fits.append(fit_map(model, pix, a_k, m_k, theta, Phi, prior=args.prior, jitter_deg=args.jitter))
        s_k = summarise(model, fits[-1], log_true, c_star, Phi, model.R0)
        print(f"  seed {seed}: centre {s_k['centre_fit']:+.3f} ± {s_k['centre_se']:.3f}, patch mean "
              f"{s_k['patch_mean_fit']:+.3f}, ring mean {s_k['ring_mean_fit']:+.3f} ± {s_k['ring_mean_se']:.3f}, "
              f"{s_k['jacobian_evals']} J, {time.perf_counter() - t1:.1f} s", flush=True)
    fit = fits[0]
    res = summarise(model, fit, log_true, c_star, Phi, model.R0)
    if args.replicates > 1:
        target = fit_map(model, pix, *data(args.seed, 0.0), theta, Phi, prior=args.prior, jitter_deg=args.jitter)
        res["replicate_spread"] = replicate_spread(model, fits, target, model.R0)
        res["replicate_spread"]["target_centre"] = summarise(model, target, log_true, c_star, Phi, model.R0)["centre_fit"]
    wall = time.perf_counter() - t0
    print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res.items()})
    with atomic_h5(out / "modulus_map.h5") as f:
        f.attrs["kind"] = "fit_modulus_map"
        f.attrs["truth"] = np.asarray(truth)
        f.attrs["truth_columns"] = "E_ratio, P_ratio, radius (P_ratio and radius known to the fit)"
        f.attrs["h"] = h
        f.attrs["jitter_deg"] = args.jitter
        f.attrs["prior"] = args.prior
        f.attrs["wall_time_s"] = wall
        f["bump_centres"] = centres
        f["bump_centres"].attrs["units"] = "µm"
        f["coefficients"] = fit["z"]
        f["coefficients_se"] = fit["se_coef"]
        f["log_modulus"] = fit["log_modulus"]
        f["log_modulus"].attrs["note"] = "per triangle: log(E / E_wall) of the fit"
        f["log_modulus_se"] = fit["se_map"]
        f["log_modulus_truth"] = log_true
        f["log_modulus_projected_truth"] = Phi @ c_star
        f["angle"], f["mask"] = angle, mask
        if args.replicates > 1:
            f["replicates/seeds"] = np.arange(args.seed, args.seed + args.replicates)
            f["replicates/log_modulus"] = np.array([r["log_modulus"] for r in fits])
            f["replicates/log_modulus_se"] = np.array([r["se_map"] for r in fits])
            f["replicates/log_modulus_noise_free"] = target["log_modulus"]
            f["replicates"].attrs["note"] = ("per replicate and triangle: the fitted log(E / E_wall) and its SE; "
                                             "noise_free: the same fit to the jitter-free field")
    _plot(out / "modulus_map.png", model, fit, log_true, Phi @ c_star, centres)
    _common.report({**res, "truth": truth, "h": h, "wall_time": wall})


if __name__ == "__main__":
    main()
