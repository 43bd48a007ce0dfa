"""Fit a smooth modulus map to a microtubule-orientation field, with pointwise error bars.

The patch fit (`orientation_fit.py`) assumes the shape of the answer: a circular patch with one E ratio. Here
the modulus is a field. The loads (turgor, the patch's pressure ratio and radius) are taken as known, and the
modulus of every triangle is

    E_e = E_wall · exp(Σ_k c_k φ_k(x_e)),     φ_k(x) = exp(−|x − x_k|² / 2ℓ²),

Gaussian bumps on a square grid of `spacing` (default R₀) within the pixel window (3R₀), ℓ = 0.75 × spacing:
beyond the window every bump has decayed and E = E_wall. The start c = 0 is a uniform wall. The data are
those of `orientation_fit.py` (1 µm pixels within 3R₀, Gaussian angle jitter, a missing sector), made from
the *sharp* truth patch (E ratio 0.7, P ratio 2.0, R 2.5 µm).

**Fit.** The same nematic residuals r (`orientation_fit.residuals`) plus a quadratic prior: minimise
`Σ r² + cᵀ P c`, `P = α I + β G`, by `orientation_fit.fit_lm(param=ModulusMap(...), prior=P)`, with the exact
Jacobian ∂r/∂c through the implicit adjoint of the shell Newton (reverse mode: one factorisation for all rows).
The ridge α = 0.1 (default; a bump amplitude of ~1 costs as much as ~0.1 of misfit, whose noise floor is
≈ v · Σ 2w) keeps the coefficients that the orientations barely see near the wall's modulus.

**Smoothness prior (`--smooth β`).** The roughness penalised is that of the map a biologist reads, its
Dirichlet energy `∫ |∇ log E|² dx = cᵀ G c` (`roughness_matrix`), which this basis gives in closed form on
the plane: `G_kl = ∫ ∇φ_k · ∇φ_l = π (1 − d_kl²/4ℓ²) exp(−d_kl²/4ℓ²)` (d_kl the distance of the two bump
centres). Chosen over a graph Laplacian of the bump grid, `Σ_{k~l} (c_k − c_l)²`, because the bumps overlap
(ℓ = 0.75 × spacing): differences of neighbouring coefficients are not the slopes of the map, and which
bumps are "neighbours" (4 or 8, at the window's edge) is a choice the energy does not need. G is a Gram
matrix, hence positive semi-definite, and dimensionless (a 2-D Dirichlet energy does not change with the
length unit), so β is in units of misfit per unit of ∫|∇ log E|²: an isolated bump of amplitude a costs
β π a². Per unit Σc² on the 29-bump grid, equal coefficients cost 2.93 β and a checkerboard of ±1 only
0.63 β (computed from G): overlapping bumps of alternating sign nearly cancel, so that map is nearly flat,
where a grid Laplacian would penalise it most. The integral runs over the plane; the outer bumps reach past
the wall (±4R), where their slopes are then penalised too (slopes that the pixels within 3R barely see).
β = 0 is the ridge alone (exactly the numbers of the ridge fit); the script's default β = 0.03 (`SMOOTH`,
measured: fits/README.md) cuts the map's RMS error by a fifth and keeps the patch centre within half an SE of
the truth on average; `fit_map`'s own default is β = 0 (it needs the roughness matrix otherwise).

**Map and pressure together (`--fit-pressure`).** Otherwise the patch's pressure ratio is known; with it,
`z = (c, log P_ratio)` (`orientation_fit.ModulusMapAndPressure`, whose column ∂r/∂log P comes from the same
implicit adjoint as ∂r/∂c) and `P` gains a zero row and column: no prior on the pressure, started at
`--pressure-start` (1.5). Reported: P ratio ± SE and its correlation with the centre bump's
coefficient and with the map at the patch centre (a softer patch and a larger pressure turn the
orientations alike: the trade-off shows up there, ρ ≈ −0.8 … −0.9). Measured (fits/README.md): along that
trade-off the priors place the fit (P ≈ 1.4 for a truth of 2.0, the patch's softening shrunk away), so with
the pressure fitted P ± SE describes the penalised estimator, not the true pressure.

**Error bars.** The sandwich of `orientation_fit.error_bars` with `H = JᵀJ + P`: the spread of this
(penalised, hence smoothed and slightly shrunk) estimator over jitter; pointwise `se(x) = √(φ(x)ᵀ C φ(x))`.
`--replicates N` checks them: the pointwise spread of N fits (seeds seed…) against their mean SE, and how often
a replicate's 2 SE holds the fit to the jitter-free field (the estimator's own aim; `replicate_spread`).

**What the map is compared with.** A smooth basis cannot make a sharp edge, so the fit is judged against the
truth *projected* onto the basis (area-weighted least squares of log(E_true/E_wall) over the triangles within
the window): the best map this basis holds. Reported: its value and the fit's at the patch centre, the fit's
mean in the patch (r < R) and in the ring 1.5R < r < 3R, and the RMS difference fit − projection.

    python fits/modulus_map.py [--quick] [--jitter 10] [--spacing 2.5] [--prior 0.1] [--smooth β]
                               [--fit-pressure] [--replicates N] [--out DIR]

writes `modulus_map.h5` / `.png` and a `RESULT {json}` line.
"""

from __future__ import annotations

import time

import _fits_common as _common  # noqa: F401  (path, float64)
import jax.numpy as jnp
import numpy as np

import orientation_fit as of
from rhjax.errors import ParameterError, check_array, check_real
from rhjax.wall import WallModel

__all__ = ["bump_basis", "fit_map", "precision", "projected_truth", "roughness_matrix"]

# The default β of `--smooth`, chosen by measurement (fits/README.md, 10 replicates at β = 0, 0.01, 0.03, 0.1,
# 0.3): the RMS error of the map falls to β = 0.1, but beyond 0.03 the patch centre's mean shrinks towards the
# wall by more than half its SE (β = 0.1: 1.6 SE from the truth), a bias the error bar does not show.
SMOOTH = 0.03
# With the pressure fitted too the default is the ridge alone: the smoothness prior narrows the error bars of
# log P without removing the bias the priors put along the softening/pressure trade-off, so the true P ratio lay
# within 2 SE in 1 of 10 replicates at β = 0.03 against 8 of 10 at β = 0 (fits/README.md).
SMOOTH_WITH_PRESSURE = 0.0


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


def roughness_matrix(centres, ell: float) -> np.ndarray:
    """Host: `G (K, K)` with `cᵀ G c = ∫_{R²} |∇ Σ_k c_k φ_k|² dx` for Gaussian bumps of width `ell` at `centres`
    (module docstring: `G_kl = π (1 − d²/4ℓ²) exp(−d²/4ℓ²)`)."""
    centres = np.asarray(centres, float)
    ell = check_real("ell", ell, 0.0, lo_open=True)
    x = ((centres[:, None, :] - centres[None]) ** 2).sum(-1) / (4 * ell**2)
    return np.pi * (1 - x) * np.exp(-x)


def precision(prior: float, smooth: float = 0.0, roughness=None, *, fit_pressure: bool = False) -> np.ndarray:
    """Host: the precision `P = α I + β G` of the map's prior (`fit_lm(prior=P)`), `α = prior`, `β = smooth`,
    `G = roughness` (`roughness_matrix`, needed when β > 0); with `fit_pressure` one more row and column of
    zeros: log P_ratio is not penalised. Raises `ParameterError` for α or β < 0 or a G of the wrong shape."""
    alpha, beta = check_real("prior", prior, 0.0), check_real("smooth", smooth, 0.0)
    if roughness is None:
        if beta > 0:
            raise ParameterError("parameter 'roughness': needed when 'smooth' > 0 (roughness_matrix(centres, ell))")
        raise ParameterError("parameter 'roughness': the (K, K) roughness matrix sets the map's size K")
    G = check_array("roughness", roughness, (None, None))
    if G.shape[0] != G.shape[1]:
        raise ParameterError(f"parameter 'roughness' has shape {G.shape}: must be square (K, K)")
    P = alpha * np.eye(G.shape[0]) + beta * G  # β = 0: exactly α I (the ridge fit's numbers)
    return np.pad(P, ((0, 1), (0, 1))) if fit_pressure else P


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


def fit_map(model, pix, angle, mask, theta, Phi, *, prior: float = 0.1, smooth: float = 0.0, roughness=None,
            fit_pressure: bool = False, pressure_start: float = 1.5, jitter_deg: float = 10.0,
            se_tol: float = 0.05, max_iter: int = 30):
    """The modulus-map fit (module docstring).

    **Main arguments.** `theta`: the known loads, radius and wall (its E_ratio is replaced by 1: the map is
    the patch); `Phi (T, K)`: the basis (`bump_basis`); `prior` α, `smooth` β and `roughness` G: the prior
    `P = α I + β G` (`precision`; G defaults to none, which only β = 0 allows); `fit_pressure`: fit log P_ratio
    too, unpenalised, from `pressure_start` (theta's P_ratio is then not used).

    **Other arguments.** `jitter_deg`, `se_tol`, `max_iter`: those of `orientation_fit.fit_lm`.

    Returns the `fit_lm` result dict (`z`: all fitted parameters) plus the map's coefficients `coef (K,)`, their
    `se_coef` and covariance `cov (K, K)`, the pointwise map `log_modulus (T,)` and its `se_map (T,)`,
    `precision` (the P used), `cov_full`, `corr_full` (all parameters) and with `fit_pressure` `P_ratio`,
    `P_ratio_se` (P × the SE of log P), `log_P_se`, `corr_log_P_coef (K,)` and `corr_log_P_map (T,)`: the
    correlation of log P with each coefficient and with the map at each triangle.
    """
    K = Phi.shape[1]
    log_P0 = np.log(check_real("pressure_start", pressure_start, 0.0, lo_open=True))
    if roughness is None and check_real("smooth", smooth, 0.0) == 0:
        roughness = np.zeros((K, K))  # the ridge alone: the matrix only gives P its size
    P = precision(prior, smooth, roughness, fit_pressure=fit_pressure)
    if P.shape[0] != K + fit_pressure:
        raise ParameterError(f"parameter 'roughness' has shape {np.shape(roughness)}: must be ({K}, {K}) for {K} bumps")
    base = theta.replace(E_ratio=jnp.asarray(1.0))
    if fit_pressure:
        param = of.ModulusMapAndPressure(base, jnp.asarray(Phi))
        z0 = np.append(np.zeros(K), log_P0)
    else:
        param, z0 = of.ModulusMap(base, jnp.asarray(Phi)), np.zeros(K)
    fit = of.fit_lm(model, pix, angle, mask, z0, jitter_deg=jitter_deg, se_tol=se_tol, max_iter=max_iter,
                    param=param, prior=P)
    eb = of.error_bars(fit["J"], fit["r"], fit["w"], mask, jitter_deg, P)
    coef, cov = fit["z"][:K], eb["cov"][:K, :K]
    se_map = np.sqrt(np.einsum("ek,kl,el->e", Phi, cov, Phi))
    fit.update(coef=coef, se_coef=eb["se"][:K], cov=cov, cov_full=eb["cov"], corr_full=eb["corr"], precision=P,
               jitter_hat_deg=eb["jitter_hat_deg"], log_modulus=Phi @ coef, se_map=se_map)
    if fit_pressure:
        log_P_se = float(eb["se"][K])
        fit.update(P_ratio=float(np.exp(fit["z"][K])), log_P_se=log_P_se,
                   P_ratio_se=float(np.exp(fit["z"][K])) * log_P_se, corr_log_P_coef=eb["corr"][K, :K],
                   corr_log_P_map=(Phi @ eb["cov"][:K, K]) / (se_map * log_P_se))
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
        "rms_fit_minus_truth": float(np.sqrt(mean((lm - log_true) ** 2, win))),
        **({"P_ratio_fit": fit["P_ratio"], "P_ratio_se": fit["P_ratio_se"], "log_P_se": fit["log_P_se"],
            "corr_log_P_centre_coefficient": float(fit["corr_log_P_coef"][int(np.argmax(Phi[centre]))]),
            "corr_log_P_centre_map": float(fit["corr_log_P_map"][centre])} if "P_ratio" in fit else {}),
    }


def replicate_means(summaries) -> dict:
    """Host: mean and SD over replicates of the `summarise` numbers a biologist reads (centre, patch and ring
    means, RMS fit − projected truth and fit − truth, and the fitted P ratio when it was fitted)."""
    keys = ["centre_fit", "patch_mean_fit", "ring_mean_fit", "rms_fit_minus_projection", "rms_fit_minus_truth",
            "P_ratio_fit", "corr_log_P_centre_coefficient", "corr_log_P_centre_map"]
    out = {}
    for k in (k for k in keys if k in summaries[0]):
        v = np.array([s[k] for s in summaries])
        out[f"{k}_mean"], out[f"{k}_sd"] = float(v.mean()), float(v.std(ddof=1))
    return out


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
    if "P_ratio" in target:  # the pressure's error bar, checked the same way (log P)
        log_P = np.log([f["P_ratio"] for f in fits])
        se_P = np.array([f["log_P_se"] for f in fits])
        out.update(log_P_spread=float(log_P.std(ddof=1)), log_P_mean_se=float(se_P.mean()),
                   log_P_se_over_spread=float(se_P.mean() / log_P.std(ddof=1)),
                   P_target_within_2se=int(np.sum(np.abs(log_P - np.log(target["P_ratio"])) <= 2 * se_P)),
                   P_target=target["P_ratio"])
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
            if "P_ratio" in fit:
                title += f" (P ratio {fit['P_ratio']:.2f} ± {fit['P_ratio_se']:.2f})"
        ax.set(xlim=(c0[0] - 3.2 * R, c0[0] + 3.2 * R), ylim=(c0[1] - 3.2 * R, c0[1] + 3.2 * R), aspect="equal",
               title=title, xlabel="x (µm)")
        fig.colorbar(pc, ax=ax, shrink=0.8, label="SE of log E" if se else "E / E_wall")
    axes[0].set_ylabel("y (µm)")
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _check_args(args) -> None:
    """Before the wall is built (`_common.Parser`): a negative β or spacing ended in a traceback after the solves."""
    from rhjax.errors import check_int, check_real  # noqa: PLC0415
    from rhjax.spec import specs  # noqa: PLC0415
    from rhjax.wall import WallParams  # noqa: PLC0415

    if args.spacing is not None:
        check_real("--spacing", args.spacing, 0.0, lo_open=True)
    check_real("--prior", args.prior, 0.0)
    if args.smooth is not None:
        check_real("--smooth", args.smooth, 0.0)
    specs(WallParams)["P_ratio"].check("--pressure-start", args.pressure_start)
    check_int("--seed", args.seed, 0)
    check_int("--replicates", args.replicates, 1)
    for beta in args.scan_smooth:
        check_real("--scan-smooth", beta, 0.0)


def main():
    from rhjax.io import atomic_h5  # noqa: PLC0415

    p = of.study_parser(__doc__)
    p.add_argument("--spacing", type=float, default=None, help="bump spacing in µm (default R0)")
    p.add_argument("--prior", type=float, default=0.1, help="ridge α on the bump coefficients")
    p.add_argument("--smooth", type=float, default=None,
                   help=f"smoothness β on ∫|∇ log E|² of the map (default {SMOOTH:g}, with --fit-pressure "
                        f"{SMOOTH_WITH_PRESSURE:g}; 0: the ridge alone)")
    p.add_argument("--fit-pressure", action="store_true",
                   help="fit the patch's pressure ratio with the map (unpenalised; otherwise it is known)")
    p.add_argument("--pressure-start", type=float, default=1.5, help="start of the fitted pressure ratio")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--replicates", type=int, default=1,
                   help="noise replicates (seeds seed, seed + 1, …): >1 also checks the map's error bars against "
                        "their spread (a noise-free fit is the reference)")
    p.add_argument("--scan-smooth", type=float, nargs="+", default=[], metavar="β",
                   help="after the study, the same replicates again at each of these β (the table of fits/README.md; "
                        "one process, so the programs are compiled once)")
    p.add_check(_check_args)
    args = p.parse_args()
    if args.smooth is None:
        args.smooth = SMOOTH_WITH_PRESSURE if args.fit_pressure else SMOOTH
    # bad options fail here, before a mesh is built or anything traced
    check_real("prior", args.prior, 0.0)
    for beta in (args.smooth, *args.scan_smooth):
        check_real("smooth", beta, 0.0)
    check_real("pressure_start", args.pressure_start, 0.0, lo_open=True)
    out = _common.out_dir(args)
    truth = of.TRUTH
    t0 = time.perf_counter()
    h, model, pix = of.study_wall(args.quick)
    theta = of.theta_of(model, jnp.log(jnp.asarray(truth)))
    spacing = args.spacing or model.R0
    Phi, centres = bump_basis(model, spacing)
    G = roughness_matrix(centres, 0.75 * spacing)  # the width of bump_basis
    options = dict(prior=args.prior, smooth=args.smooth, roughness=G, fit_pressure=args.fit_pressure,
                   pressure_start=args.pressure_start, jitter_deg=args.jitter)
    c_star, log_true = projected_truth(model, theta, Phi)
    q = of.true_field(model, pix, truth)
    data = lambda seed, jitter: of.synthetic(q, pix, np.random.default_rng(seed), jitter_deg=jitter,  # noqa: E731
                                             missing=args.missing, sector_start=0.25 * np.pi)
    angle, mask = data(args.seed, args.jitter)
    print(f"mesh h={h}: {model.system.n_free} dofs; {int(mask.sum())} of {mask.size} pixels present; "
          f"{Phi.shape[1]} bumps (spacing {spacing:g} µm); jitter {args.jitter}°, prior {args.prior}, "
          f"smooth {args.smooth}" + (f", P ratio fitted from {args.pressure_start}" if args.fit_pressure else ""))

    def study(smooth):
        """The replicates at β = smooth: `(fits, summary of the first, replicate spread or None, target)`."""
        fits, summaries = [], []
        for k in range(args.replicates):
            seed = args.seed + k
            t1 = time.perf_counter()
            a_k, m_k = (angle, mask) if k == 0 else data(seed, args.jitter)
            fits.append(fit_map(model, pix, a_k, m_k, theta, Phi, **{**options, "smooth": smooth}))
            summaries.append(s_k := summarise(model, fits[-1], log_true, c_star, Phi, model.R0))
            pressure = (f"P ratio {s_k['P_ratio_fit']:.3f} ± {s_k['P_ratio_se']:.3f} (corr. with the centre bump "
                        f"{s_k['corr_log_P_centre_coefficient']:+.2f}), " if args.fit_pressure else "")
            print(f"  β {smooth:g} seed {seed}: centre {s_k['centre_fit']:+.3f} ± {s_k['centre_se']:.3f}, patch mean "
                  f"{s_k['patch_mean_fit']:+.3f}, ring mean {s_k['ring_mean_fit']:+.3f} ± {s_k['ring_mean_se']:.3f}, "
                  f"{pressure}{s_k['jacobian_evals']} J, {time.perf_counter() - t1:.1f} s", flush=True)
        if args.replicates == 1:
            return fits, summaries[0], None, None
        target = fit_map(model, pix, *data(args.seed, 0.0), theta, Phi, **{**options, "smooth": smooth})
        spread = replicate_spread(model, fits, target, model.R0)
        spread["target_centre"] = summarise(model, target, log_true, c_star, Phi, model.R0)["centre_fit"]
        spread.update(replicate_means(summaries))
        return fits, summaries[0], spread, target

    fits, res, spread, target = study(args.smooth)
    fit = fits[0]
    if spread is not None:
        res["replicate_spread"] = spread
    scan = []
    for beta in args.scan_smooth:  # the same seeds again: one row of the β table each
        _, s_b, spread_b, _ = study(beta)
        scan.append({"smooth": beta, **{k: v for k, v in s_b.items() if isinstance(v, float)}, **(spread_b or {})})
    if scan:
        res["smooth_scan"] = scan
    res.update(smooth=args.smooth, fit_pressure=bool(args.fit_pressure))
    wall = time.perf_counter() - t0
    print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res.items()})
    with atomic_h5(out / "modulus_map.h5") as f:
        f.attrs["kind"] = "fit_modulus_map"
        f.attrs["truth"] = np.asarray(truth)
        f.attrs["truth_columns"] = ("E_ratio, P_ratio, radius (" + ("radius known to the fit, P_ratio fitted)"
                                    if args.fit_pressure else "P_ratio and radius known to the fit)"))
        f.attrs["h"] = h
        f.attrs["jitter_deg"] = args.jitter
        f.attrs["prior"] = args.prior
        f.attrs["prior_note"] = "ridge α: the prior is c' P c with P = α I + β G (dataset prior_precision)"
        f.attrs["smooth"] = args.smooth
        f.attrs["smooth_note"] = ("β on the Dirichlet energy ∫|∇ log E|² dx = c' G c of the map, "
                                  "G_kl = π (1 − d²/4ℓ²) exp(−d²/4ℓ²) (dataset roughness)")
        f.attrs["fit_pressure"] = bool(args.fit_pressure)
        if args.fit_pressure:
            f.attrs["pressure_start"] = args.pressure_start
            f.attrs["P_ratio_fit"], f.attrs["P_ratio_se"] = fit["P_ratio"], fit["P_ratio_se"]
            f.attrs["log_P_ratio_se"] = fit["log_P_se"]
            f.attrs["corr_log_P_centre_coefficient"] = res["corr_log_P_centre_coefficient"]
            f.attrs["corr_log_P_centre_map"] = res["corr_log_P_centre_map"]
            f["corr_log_P_map"] = fit["corr_log_P_map"]
            f["corr_log_P_map"].attrs["note"] = "per triangle: correlation of the fitted log P_ratio and log E"
        f.attrs["wall_time_s"] = wall
        f["bump_centres"] = centres
        f["bump_centres"].attrs["units"] = "µm"
        f["coefficients"] = fit["coef"]
        f["coefficients_se"] = fit["se_coef"]
        f["roughness"] = G
        f["prior_precision"] = fit["precision"]
        f["prior_precision"].attrs["note"] = ("P of the prior z' P z, z = the coefficients"
                                              + (" and log P_ratio (unpenalised: last row zero)"
                                                 if args.fit_pressure else ""))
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
            if args.fit_pressure:
                f["replicates/P_ratio"] = np.array([r["P_ratio"] for r in fits])
                f["replicates/log_P_ratio_se"] = np.array([r["log_P_se"] for r in fits])
                f["replicates"].attrs["P_ratio_noise_free"] = target["P_ratio"]
            f["replicates"].attrs["note"] = ("per replicate and triangle: the fitted log(E / E_wall) and its SE; "
                                             "noise_free: the same fit to the jitter-free field")
        if scan:
            keys = sorted({k for row in scan for k, v in row.items() if isinstance(v, (int, float))})
            f["smooth_scan"] = np.array([[row.get(k, np.nan) for k in keys] for row in scan], float)
            f["smooth_scan"].attrs["columns"] = ", ".join(keys)
            f["smooth_scan"].attrs["note"] = ("one row per β of --scan-smooth: the first replicate's numbers and, "
                                              "with --replicates > 1, the replicate spread and means")
    _plot(out / "modulus_map.png", model, fit, log_true, Phi @ c_star, centres)
    _common.report({**res, "truth": truth, "h": h, "wall_time": wall})


if __name__ == "__main__":
    main()
