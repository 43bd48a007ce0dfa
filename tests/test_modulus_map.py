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


@pytest.mark.slow  # ~2 min: 10 map fits and a noise-free one
def test_map_error_bars_match_the_replicate_spread(fitted):
    """Over 10 noise replicates (seeds 1–10) the map's reported pointwise SE is within a factor 1.5 of the
    spread of the fitted maps (centre, patch, ring, window), and the noise-free fit (the penalised estimator's
    aim) lies within 2 SE at the patch centre in ≥ 9 of 10 (measured: SE / spread 1.07, 1.25, 1.16, 1.17;
    10 / 10)."""
    model, pix, theta, Phi, angle, mask, fit, _ = fitted
    q = of.true_field(model, pix, TRUTH)
    data = lambda seed, jitter: of.synthetic(q, pix, np.random.default_rng(seed), jitter_deg=jitter,  # noqa: E731
                                             sector_start=0.25 * np.pi)
    fits = [fit] + [mm.fit_map(model, pix, *data(seed, 10.0), theta, Phi) for seed in range(2, 11)]
    target = mm.fit_map(model, pix, *data(1, 0.0), theta, Phi)
    s = mm.replicate_spread(model, fits, target, model.R0)
    print(s)
    for region in ("centre", "patch", "ring", "window"):
        assert 1 / 1.5 < s[f"{region}_se_over_spread"] < 1.5, (region, s)
    assert s["centre_target_within_2se"] >= 9, s
