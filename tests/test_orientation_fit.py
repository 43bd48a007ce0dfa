"""The microtubule-orientation fit (fits/orientation_fit.py) recovers (E ratio, P ratio, R) with honest error bars.

Synthetic data: truth E 0.7, P 2.0, R 2.5 µm on the coarse wall (`wall_model(h=4)`; the ten replicates on the
study mesh, h = 2.5), 1 µm pixel grid within 3R, 10° Gaussian angle jitter, a 108° sector (30 % of the annulus)
missing. Fits start at (1.0, 1.5, 2.25).
"""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "fits"))

import orientation_fit as of  # noqa: E402

from rhjax.wall import wall_model  # noqa: E402

TRUTH = of.TRUTH
Z_TRUE = np.log(TRUTH)


@pytest.fixture(scope="module")
def setup():
    model = wall_model(h=4)
    pix = of.pixels(model)
    return model, pix, of.true_field(model, pix, TRUTH)


def _data(q, pix, seed, jitter=10.0):
    return of.synthetic(q, pix, np.random.default_rng(seed), jitter_deg=jitter, sector_start=0.25 * np.pi)


Z0 = np.log([1.0, 1.5, 2.25])


@pytest.mark.slow  # ~55 s: the zero-residual fit runs to se_tol 1e-3
def test_noise_free_recovery(setup):
    """Without jitter the fit lands on the truth from a start far off it (the pipeline and the gradients are
    right)."""
    model, pix, q = setup
    ann = (pix.r >= 1) & (pix.r <= 1.5)
    angle, mask = _data(q, pix, 0, jitter=0.0)
    assert 0.25 <= 1 - mask[ann].mean() <= 0.35  # the missing sector takes ~30 % of the annulus
    fit = of.fit_lm(model, pix, angle, mask, Z0, se_tol=1e-3)  # zero residuals: Gauss–Newton is quadratic here
    assert np.max(np.abs(fit["z"] - Z_TRUE)) < 2e-3
    assert fit["misfit"] < 1e-6


def test_one_jittered_replicate_within_its_error_bars(setup):
    """With jitter one replicate lies within its 2σ and the residuals give back the jitter."""
    model, pix, q = setup
    angle, mask = _data(q, pix, 1)
    fit = of.fit_lm(model, pix, angle, mask, Z0)
    eb = of.error_bars(fit["J"], fit["r"], fit["w"], mask, 10.0)
    assert np.all(np.abs(fit["z"] - Z_TRUE) <= 2 * eb["se"])
    assert 7.5 < eb["jitter_hat_deg"] < 12.5
    assert np.all(eb["se"] >= 0.95 * eb["crb"])  # the weighted fit does not beat the Cramér–Rao bound
    assert eb["corr"][0, 1] < -0.5  # softening and extra pressure trade off (same-sign field change)


@pytest.fixture(scope="module")
def ten():
    """10 noise replicates (seeds 0–9) on the study mesh (`study_wall(quick=False)`: h = 2.5, edges 0.625 µm on
    the patch circle), ~2.5 min. On the coarse h = 4 mesh (1 µm edges, the size of the pixel blur) the
    radius's sensitivity is lumpy at the triangle scale and its error bars cover the truth in only 7 of 10
    (fits/README.md)."""
    _, model, pix = of.study_wall(quick=False)
    return of.summary(of.replicates(model, pix, TRUTH, 10, log=lambda *a: None), TRUTH)


@pytest.mark.slow
def test_ten_replicates_coverage_and_spread(ten):
    """The truth is within each fit's own 2σ in ≥ 9 of 10 replicates for each of E ratio, P ratio and R, and
    the mean reported standard error of every parameter is within a factor 1.5 of the replicate spread
    (measured: coverage 9, 9, 9; SE / spread 1.22, 1.15, 0.82)."""
    assert min(ten["within_2se"]) >= 9, ten
    ratio = np.asarray(ten["se_over_spread"])
    assert np.all((ratio > 1 / 1.5) & (ratio < 1.5)), ten


@pytest.mark.slow  # the field and Jacobian programs of the h = 4 wall, then six field solves
def test_patch_jacobian_equals_finite_differences(setup):
    """∂r/∂(log E ratio, log P ratio, log R) through the implicit adjoint against central differences of the
    residuals (weights frozen), at a point off the truth so the residuals are not zero. The R column goes
    through the radius morph of the mesh and the pixel blur."""
    model, pix, q = setup
    angle, mask = _data(q, pix, 2)
    z = Z_TRUE + np.array([0.05, -0.05, 0.03])
    r, J, w, u = of.jacobian(model, pix, z, angle, mask)
    assert np.all(np.isfinite(J)) and np.linalg.matrix_rank(J) == 3
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-5
        rp, rm = (np.asarray(of.residuals(of.field(model, pix, z + s * e, u)[0], angle, mask, w)[0]) for s in (1, -1))
        fd = (rp - rm) / 2e-5
        assert np.linalg.norm(fd - J[:, k]) <= 1e-5 * np.linalg.norm(J[:, k]), (k, np.linalg.norm(fd - J[:, k]),
                                                                               np.linalg.norm(J[:, k]))


def _nan(a):
    return np.full_like(a, np.nan)


@pytest.mark.parametrize("change, message", [
    (dict(jitter_deg=0.0), r"parameter 'jitter_deg' = 0: must be in \(0, inf\)"),  # gave error bars [0, 0, 0]
    (dict(jitter_deg=float("nan")), r"parameter 'jitter_deg' = nan"),
    (dict(jitter_deg=-10.0), r"parameter 'jitter_deg' = -10"),
    (dict(max_iter=0), r"parameter 'max_iter' = 0"),  # returned the start as "the fit"
    (dict(mask=np.zeros_like), r"parameter 'mask': 0 present pixel\(s\) for 3 parameters"),  # raw LinAlgError
    (dict(mask=lambda m: np.eye(1, m.size)[0]), r"parameter 'mask': 1 present pixel\(s\) for 3 parameters"),
    (dict(angle=_nan), r"parameter 'angle\[0\]' = nan: must be finite"),  # raw LinAlgError
    (dict(angle=lambda a: a[:3]), r"parameter 'angle' has shape \(3,\)"),  # raw IndexError
    (dict(z0=np.log([1.0, 1.5])), r"parameter 'z0' has shape \(2,\): must have shape \(3,\)"),
])
def test_fit_inputs_are_checked_before_any_solve(setup, change, message):
    """Found by probing the fits: each of these ran (or crashed deep in numpy) instead of a named error."""
    from rhjax.errors import ParameterError

    model, pix, q = setup
    angle, mask = _data(q, pix, 0)
    kw = {"jitter_deg": 10.0, "max_iter": 40, "z0": Z0, **change}
    angle, mask = kw.pop("angle", lambda a: a)(angle), kw.pop("mask", lambda m: m)(mask)
    with pytest.raises(ParameterError, match=message):
        of.fit_lm(model, pix, angle, mask, kw.pop("z0"), **kw)


def test_a_fit_stopped_by_max_iter_says_so(setup):
    model, pix, q = setup
    angle, mask = _data(q, pix, 0)
    with pytest.warns(RuntimeWarning, match=r"fit_lm: not converged \(max_iter = 1 trial points\)"):
        fit = of.fit_lm(model, pix, angle, mask, Z0, max_iter=1)
    assert fit["converged"] is False
