"""The modulus-map fit (fits/modulus_map.py): a smooth log-modulus field recovered from a jittered, partly missing
microtubule-orientation field around the sharp soft patch of the orientation fit (E 0.7; P 2.0 and R 2.5 µm
known), with pointwise error bars, on the coarse wall (`wall_model(h=4)`)."""

import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "fits"))

import modulus_map as mm  # noqa: E402
import orientation_fit as of  # noqa: E402

from rhjax.wall import wall_model  # noqa: E402

TRUTH = of.TRUTH
BETA = mm.SMOOTH  # the smoothness β the slow tests use: the script's default


@pytest.fixture(scope="module")
def fitted():
    model = wall_model(h=4)
    pix = of.pixels(model)
    theta = of.theta_of(model, jnp.log(jnp.asarray(TRUTH)))
    Phi, _ = mm.bump_basis(model, model.R0)
    c_star, log_true = mm.projected_truth(model, theta, Phi)
    q = of.true_field(model, pix, TRUTH)
    angle, mask = of.synthetic(q, pix, np.random.default_rng(1), jitter_deg=10.0, sector_start=0.25 * np.pi)
    fit = mm.fit_map(model, pix, angle, mask, theta, Phi)
    return model, pix, theta, Phi, angle, mask, fit, mm.summarise(model, fit, log_true, c_star, Phi, model.R0)


def test_soft_patch_recovered_within_its_error_bars(fitted):
    """The map is significantly soft at the patch centre and equal to the truth there within 2 SE; the ring
    1.5R–3R is the wall's modulus within 2 SE; the residuals give back the jitter."""
    *_, s = fitted
    print(s)
    assert s["coefficients"] == 29 and s["jacobian_evals"] >= 2  # the fit moved
    assert s["centre_fit"] < -3 * s["centre_se"]  # soft, detected
    assert abs(s["centre_fit"] - s["centre_truth"]) <= 2 * s["centre_se"]
    assert s["patch_mean_fit"] < -0.1  # the patch as a whole is soft (smoothed by the basis and the prior)
    assert abs(s["ring_mean_fit"]) <= 2 * s["ring_mean_se"]
    assert 7.5 < s["jitter_hat_deg"] < 12.5


def test_map_jacobian_equals_finite_differences(fitted):
    """∂r/∂c through the implicit adjoint equals central differences of the residuals (weights frozen), for the
    bump at the patch centre and one in the ring."""
    model, pix, theta, Phi, angle, mask, fit, _ = fitted
    param = of.ModulusMap(theta.replace(E_ratio=jnp.asarray(1.0)), jnp.asarray(Phi))
    z = fit["z"]
    keep = np.flatnonzero(mask > 0)  # the present pixels, as the fit used them: its compiled programs serve
    pix, angle, mask = of.take(pix, keep), angle[keep], np.ones(keep.size)
    assert param.valid(model, z) and not param.valid(model, z + 3.0)  # a map beyond 10× the wall is refused
    r, J, w, u = of.jacobian(model, pix, z, angle, mask, fit["u"], param)
    cen = np.asarray(model.mesh.patch_center)
    _, centres = mm.bump_basis(model, model.R0)
    d = np.hypot(*(centres - cen).T)
    for k in (int(np.argmin(d)), int(np.argmin(np.abs(d - 2 * model.R0)))):
        e = np.zeros_like(z)
        e[k] = 1e-5
        rp = np.asarray(of.residuals(of.field(model, pix, z + e, u, param)[0], angle, mask, w)[0])
        rm = np.asarray(of.residuals(of.field(model, pix, z - e, u, param)[0], angle, mask, w)[0])
        fd = (rp - rm) / 2e-5
        assert np.linalg.norm(fd - J[:, k]) <= 1e-5 * np.linalg.norm(J[:, k]), (k, np.linalg.norm(fd - J[:, k]))


def _roughness(model):
    _, centres = mm.bump_basis(model, model.R0)
    return mm.roughness_matrix(centres, 0.75 * model.R0)


@pytest.mark.slow  # ~10 s: two map fits on the fixture's compiled programs
def test_smoothness_prior_compiles_nothing_and_smooths_the_map(fitted):
    """β = 0 with the roughness matrix given is the ridge fit (to 1e-9; the last bits of a second fit in one
    process may differ from the first's — across processes the RESULT line is bit-identical, fits/README.md);
    a β > 0 compiles no program (the prior lives on the host) and gives a map with a smaller Dirichlet energy
    cᵀ G c and smaller error bars."""
    from helpers import count_compiles

    model, pix, theta, Phi, angle, mask, fit, _ = fitted
    G = _roughness(model)
    with count_compiles() as compiles:
        ridge = mm.fit_map(model, pix, angle, mask, theta, Phi, smooth=0.0, roughness=G)
        smooth = mm.fit_map(model, pix, angle, mask, theta, Phi, smooth=BETA, roughness=G)
    assert compiles == [], compiles
    assert np.allclose(ridge["z"], fit["z"], rtol=1e-9, atol=1e-12)
    assert np.allclose(ridge["se_map"], fit["se_map"], rtol=1e-9, atol=1e-12)
    energy = lambda c: float(c @ G @ c)  # noqa: E731
    print(energy(fit["coef"]), energy(smooth["coef"]), fit["se_map"].max(), smooth["se_map"].max())
    assert energy(smooth["coef"]) < 0.9 * energy(fit["coef"])
    assert np.all(smooth["se_map"] <= fit["se_map"] + 1e-12)


@pytest.fixture(scope="module")
def pressure_fitted(fitted):
    model, pix, theta, Phi, angle, mask, *_ = fitted
    fit = mm.fit_map(model, pix, angle, mask, theta, Phi, smooth=BETA, roughness=_roughness(model),
                     fit_pressure=True)
    c_star, log_true = mm.projected_truth(model, theta, Phi)
    return fit, mm.summarise(model, fit, log_true, c_star, Phi, model.R0)


@pytest.mark.slow  # ~45 s: the map-and-pressure parameterisation compiles its own programs
def test_map_and_pressure_fit_recovers_the_pressure(fitted, pressure_fitted):
    """Fitting log P_ratio with the map (from 1.5, unpenalised) lands within 2 SE of its own aim, the same fit
    to the jitter-free field, and reports the softening/pressure trade-off: log P strongly anti-correlated with
    the map at the patch centre (a softer centre and a larger pressure turn the orientations alike; the patch
    fit's ρ(E, P) is −0.88). Measured (seed 1, β = 0.03): P 1.41 ± 0.17, aim 1.40, ρ −0.82 (map at the centre),
    −0.53 (centre bump). The truth P 2.0 is 2.8 SE away: along the trade-off the priors, not the data, place
    the fit (fits/README.md), so the truth is not asserted."""
    model, pix, theta, Phi, *_ = fitted
    fit, s = pressure_fitted
    print(s)
    assert fit["z"].shape == (30,) and not fit["precision"][29].any()  # the pressure is not penalised
    q = of.true_field(model, pix, TRUTH)
    angle0, mask0 = of.synthetic(q, pix, np.random.default_rng(1), jitter_deg=0.0, sector_start=0.25 * np.pi)
    aim = mm.fit_map(model, pix, angle0, mask0, theta, Phi, smooth=BETA, roughness=_roughness(model),
                     fit_pressure=True)
    print("aim", aim["P_ratio"])
    assert abs(np.log(s["P_ratio_fit"] / aim["P_ratio"])) <= 2 * s["log_P_se"]
    assert s["corr_log_P_centre_map"] < -0.7 and s["corr_log_P_centre_coefficient"] < -0.4


@pytest.mark.slow  # rides on the map-and-pressure fixture's compiled programs
def test_pressure_jacobian_column_equals_finite_differences(fitted, pressure_fitted):
    """∂r/∂log P (and ∂r/∂c of the centre bump) of `ModulusMapAndPressure` through the implicit adjoint equal
    central differences of the residuals (weights frozen) at the map-and-pressure optimum."""
    model, pix, theta, Phi, angle, mask, *_ = fitted
    fit, _ = pressure_fitted
    param = of.ModulusMapAndPressure(theta.replace(E_ratio=jnp.asarray(1.0)), jnp.asarray(Phi))
    z = fit["z"]
    keep = np.flatnonzero(mask > 0)
    pix, angle, mask = of.take(pix, keep), angle[keep], np.ones(keep.size)
    assert param.valid(model, z) and not param.valid(model, np.append(z[:-1], np.log(1e4)))
    r, J, w, u = of.jacobian(model, pix, z, angle, mask, fit["u"], param)
    centre = int(np.argmax(Phi[np.argmin(np.hypot(*(np.asarray(model.mesh.centroids)
                                                      - np.asarray(model.mesh.patch_center)).T))]))
    for k in (z.size - 1, centre):
        e = np.zeros_like(z)
        e[k] = 1e-5
        rp = np.asarray(of.residuals(of.field(model, pix, z + e, u, param)[0], angle, mask, w)[0])
        rm = np.asarray(of.residuals(of.field(model, pix, z - e, u, param)[0], angle, mask, w)[0])
        fd = (rp - rm) / 2e-5
        print(k, np.linalg.norm(fd - J[:, k]) / np.linalg.norm(J[:, k]))
        assert np.linalg.norm(fd - J[:, k]) <= 1e-5 * np.linalg.norm(J[:, k]), (k, np.linalg.norm(fd - J[:, k]))


@pytest.mark.slow  # ~1 min each: 10 map fits and a noise-free one
@pytest.mark.parametrize("smooth", [0.0, BETA], ids=["ridge", "smooth"])
def test_map_error_bars_match_the_replicate_spread(fitted, smooth):
    """Over 10 noise replicates (seeds 1–10) the map's reported pointwise SE is within a factor 1.5 of the
    spread of the fitted maps (centre, patch, ring, window), and the noise-free fit (the penalised estimator's
    aim) lies within 2 SE at the patch centre in ≥ 9 of 10 — for the ridge alone and with the smoothness
    prior (measured: SE / spread 1.07, 1.25, 1.16, 1.17 and, β = 0.03, 0.94, 1.09, 1.17, 1.16; 10 / 10 both)."""
    model, pix, theta, Phi, angle, mask, fit, _ = fitted
    q = of.true_field(model, pix, TRUTH)
    data = lambda seed, jitter: of.synthetic(q, pix, np.random.default_rng(seed), jitter_deg=jitter,  # noqa: E731
                                             sector_start=0.25 * np.pi)
    prior = dict(smooth=smooth, roughness=_roughness(model))
    first = fit if smooth == 0 else mm.fit_map(model, pix, angle, mask, theta, Phi, **prior)
    fits = [first] + [mm.fit_map(model, pix, *data(seed, 10.0), theta, Phi, **prior) for seed in range(2, 11)]
    target = mm.fit_map(model, pix, *data(1, 0.0), theta, Phi, **prior)
    s = mm.replicate_spread(model, fits, target, model.R0)
    print(s)
    for region in ("centre", "patch", "ring", "window"):
        assert 1 / 1.5 < s[f"{region}_se_over_spread"] < 1.5, (region, s)
    assert s["centre_target_within_2se"] >= 9, s


def test_roughness_matrix_is_the_dirichlet_energy_of_the_map():
    """cᵀ G c (closed form) equals ∫|∇ Σ c φ|² by quadrature on a fine grid of the plane, for random
    coefficients on a 29-bump grid (spacing 2.5 µm, ℓ = 0.75 × spacing); G is symmetric PSD. Host only."""
    s, ell = 2.5, 0.75 * 2.5
    k = np.arange(-3, 4) * s
    grid = np.stack(np.meshgrid(k, k, indexing="ij"), -1).reshape(-1, 2)
    centres = grid[np.hypot(*grid.T) <= 3 * s + 1e-9]
    assert len(centres) == 29
    G = mm.roughness_matrix(centres, ell)
    assert np.array_equal(G, G.T) and np.linalg.eigvalsh(G)[0] > 0
    x = np.linspace(-20, 20, 201)  # bumps decayed to < 1e-9 at the edge; step 0.2 µm ≪ ℓ (spectral accuracy)
    X, Y = np.meshgrid(x, x, indexing="ij")
    c = np.random.default_rng(0).standard_normal(len(centres))
    gx, gy = np.zeros_like(X), np.zeros_like(X)
    for ck, (cx, cy) in zip(c, centres):
        phi = ck * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * ell**2))
        gx -= (X - cx) / ell**2 * phi
        gy -= (Y - cy) / ell**2 * phi
    energy = np.sum(gx**2 + gy**2) * (x[1] - x[0]) ** 2
    assert c @ G @ c == pytest.approx(energy, rel=1e-6)


def test_prior_is_one_precision_matrix_and_bad_values_are_refused():
    """`precision` is α I + β G (exactly α I at β = 0: the ridge fit's numbers), with a zero row and column for
    an unpenalised pressure; β < 0, α < 0, a wrong G and a non-PSD or unsymmetric matrix are ParameterErrors
    naming the parameter, raised before any model or tracing is touched (model and pixels are None here)."""
    from rhjax.errors import ParameterError

    G = mm.roughness_matrix(np.array([[0.0, 0.0], [2.5, 0.0], [0.0, 2.5]]), 1.875)
    assert np.array_equal(mm.precision(0.1, 0.0, G), 0.1 * np.eye(3))
    assert np.array_equal(of.prior_precision(0.1, 3), 0.1 * np.eye(3))
    P = mm.precision(0.1, 0.3, G, fit_pressure=True)
    assert P.shape == (4, 4) and not P[3].any() and not P[:, 3].any()
    assert np.array_equal(P[:3, :3], 0.1 * np.eye(3) + 0.3 * G)
    assert np.array_equal(of.prior_precision(P, 4), P)
    Phi = np.ones((5, 3))
    for kw, name in ((dict(smooth=-0.1, roughness=G), "'smooth'"), (dict(prior=-1.0), "'prior'"),
                     (dict(smooth=0.1), "'roughness'"), (dict(roughness=np.eye(4)), "'roughness'"),
                     (dict(fit_pressure=True, pressure_start=0.0), "'pressure_start'")):
        with pytest.raises(ParameterError, match=name):
            mm.fit_map(None, None, None, None, None, Phi, **kw)
    with pytest.raises(ParameterError, match="'prior'.*positive semi-definite"):
        of.prior_precision(-np.eye(3), 3)
    with pytest.raises(ParameterError, match="'prior'.*symmetric"):
        of.prior_precision(np.triu(np.ones((3, 3))), 3)
    with pytest.raises(ParameterError, match="'prior'.*shape"):
        of.prior_precision(np.eye(2), 3)
