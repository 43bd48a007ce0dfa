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


def test_a_new_missing_sector_compiles_nothing(setup):
    """Found by a compile audit: the fit ran on the present pixels alone, so a mask with another count (a
    random sector: 125 pixels instead of 123) compiled both fit programs again (25–30 s). They run on the
    present pixels padded with missing ones to `PIXEL_BUCKET` now: the same programs, and the same fit as on
    the present pixels alone (zero rows add nothing)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from helpers import count_compiles

    model, pix, q = setup
    angle, mask = _data(q, pix, 1)
    of.fit_lm(model, pix, angle, mask, Z0, max_iter=2)  # compiled here (or by the tests above)
    other, other_mask = of.synthetic(q, pix, np.random.default_rng(5), sector_start=1.0)
    assert int(other_mask.sum()) != int(mask.sum())  # another count of present pixels
    with count_compiles() as compiles:
        fit = of.fit_lm(model, pix, other, other_mask, Z0, max_iter=2)
    assert compiles == [], compiles
    keep = np.flatnonzero(other_mask > 0)  # the present pixels alone: the same residuals and Jacobian rows
    r, J, _, _ = of.jacobian(model, of.take(pix, keep), fit["z"], other[keep], np.ones(keep.size))
    np.testing.assert_allclose(fit["J"][keep], J, rtol=1e-9, atol=1e-12)
    assert np.all(fit["J"][other_mask == 0] == 0) and np.all(fit["r"][other_mask == 0] == 0)
    rows = of.present_pixels(other_mask)
    assert rows.size % of.PIXEL_BUCKET == 0 and set(keep) <= set(rows)


# ------------------------------------------------------------------ inputs checked before any solve (probing)


@pytest.fixture(scope="module")
def wall():
    """The coarse wall and its pixels, nothing solved: the checks below must refuse before any solve."""
    model = wall_model(h=4)
    return model, of.pixels(model)


@pytest.mark.parametrize("call, message", [
    # the radius missing: JAX clamped z[2] to z[1] and solved a patch of radius 2.0 without a word
    (lambda m, pix: of.true_field(m, pix, (0.7, 2.0)), r"parameter 'truth' has shape \(2,\): must have shape \(3,\)"),
    (lambda m, pix: of.true_field(m, pix, (0.7, 2.0, -2.5)), r"parameter 'truth\[2\]' = -2.5: must be in \(0, inf\)"),
    (lambda m, pix: of.field(m, pix, np.log([0.7, 2.0])), r"parameter 'z' has shape \(2,\): must have shape \(3,\)"),
    (lambda m, pix: of.jacobian(m, pix, np.log([0.7, 2.0]), np.zeros(pix.phi.size), np.ones(pix.phi.size)),
     r"parameter 'z' has shape \(2,\): must have shape \(3,\)"),
    (lambda m, pix: of.jacobian(m, pix, Z_TRUE, np.zeros(5), np.ones(pix.phi.size)),
     r"parameter 'angle' has shape \(5,\)"),
])
def test_a_parameter_vector_of_the_wrong_length_is_refused(wall, call, message):
    from rhjax.errors import ParameterError

    with pytest.raises(ParameterError, match=message):
        call(*wall)


@pytest.mark.parametrize("kw, count", [
    (dict(spacing=1e-4), r"about 1.77e\+10 pixels"),  # raw MemoryError (168 GiB)
    (dict(window=1e6), r"about 1.96e\+13 pixels"),
    (dict(spacing=1e-320), r"about inf pixels"),
    (dict(spacing=0.09), r"\(radius 7.5 µm\): \d{5} pixels"),  # near the cap: the grid is counted exactly
])
def test_a_pixel_grid_beyond_the_cap_is_refused_before_it_is_made(wall, kw, count):
    from rhjax.errors import ParameterError

    with pytest.raises(ParameterError, match=rf"parameter 'spacing' = .* with 'window' = .*{count}, more than "
                                             rf"MAX_PIXELS = {of.MAX_PIXELS}"):
        of.pixels(wall[0], **kw)


@pytest.mark.parametrize("kw, message", [
    (dict(missing=2.0), r"parameter 'missing' = 2: must be in \[0, 1\)"),  # kept every pixel
    (dict(missing=float("nan")), r"parameter 'missing' = nan: must be finite"),  # kept every pixel
    (dict(missing=1.0), r"parameter 'missing' = 1: must be in \[0, 1\)"),  # only the centre pixel left
    (dict(jitter_deg=-10.0), r"parameter 'jitter_deg' = -10: must be in \[0, inf\)"),
])
def test_synthetic_data_settings_are_checked(wall, kw, message):
    from rhjax.errors import ParameterError

    pix = wall[1]
    with pytest.raises(ParameterError, match=message):
        of.synthetic(np.ones((pix.phi.size, 2)), pix, np.random.default_rng(0), **kw)


def _eb(n=20):
    rng = np.random.default_rng(0)
    return {"J": rng.normal(size=(n, 3)), "r": 0.1 * rng.normal(size=n), "w": np.full(n, 0.3), "mask": np.ones(n)}


@pytest.mark.parametrize("change, message", [
    (dict(J=np.ones((20, 3))), r"parameter 'J': the parameters are not identifiable from these data: JᵀJ \+ prior "
                               r"has rank 1 of 3"),  # raw LinAlgError: Singular matrix
    (dict(J=_eb()["J"] * [1.0, 1.0, 0.0]), r"rank 2 of 3, and the direction \([^,]+, [^,]+, [+-]1\) of z"),
    (dict(J=np.full((20, 3), np.nan)), r"parameter 'J\[0, 0\]' = nan: must be finite"),  # raw LinAlgError
    (dict(r=np.zeros(5)), r"parameter 'r' has shape \(5,\): must have shape \(20,\)"),  # accepted, SEs wrong
    (dict(mask=np.zeros(20)), r"parameter 'mask': 0 present pixel\(s\) for 3 parameters"),  # ZeroDivisionError
    (dict(w=np.zeros(20)), r"parameter 'w': 20 present pixel\(s\) \(mask > 0\) of weight 0"),  # ZeroDivisionError
    (dict(w=-np.ones(20)), r"parameter 'w\[0\]' = -1: must be in \[0, inf\)"),
])
def test_error_bars_refuse_bad_or_uninformative_inputs_by_name(change, message):
    from rhjax.errors import ParameterError

    kw = {**_eb(), **change}
    with pytest.raises(ParameterError, match=message):
        of.error_bars(kw["J"], kw["r"], kw["w"], kw["mask"], 10.0)


def test_error_bars_of_a_parameter_held_by_the_prior_alone():
    """A parameter that the data do not see but the ridge holds is identifiable (H = JᵀJ + P is regular): it
    gets SE 0 and no correlation (NaN, without numpy's 0 / 0 warning), the others finite SEs."""
    import warnings

    kw = _eb()
    kw["J"] = kw["J"] * [1.0, 1.0, 0.0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        eb = of.error_bars(kw["J"], kw["r"], kw["w"], kw["mask"], 10.0, prior=1.0)
    assert np.all(eb["se"][:2] > 0) and eb["se"][2] == 0
    assert np.all(np.isnan(eb["corr"][2])) and np.all(np.isfinite(eb["corr"][:2, :2]))


def test_summary_of_replicates_without_spread_says_nan():
    """Identical replicates (no spread) gave se_over_spread = inf with only numpy's divide warning."""
    import warnings

    rep = {"z": Z_TRUE, "se": np.full(3, 0.1), "corr": np.eye(3), "eigvecs": np.eye(3), "jitter_hat_deg": 10.0}
    other = {**rep, "z": Z_TRUE + [0.2, 0.0, 0.0]}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        same, one = of.summary([rep, rep], TRUTH), of.summary([rep, other], TRUTH)
    assert np.all(np.isnan(same["se_over_spread"]))
    assert one["se_over_spread"][0] == pytest.approx(0.1 / np.std([0.0, 0.2], ddof=1))
    assert np.all(np.isnan(one["se_over_spread"][1:]))


@pytest.mark.parametrize("argv, message", [
    (["--replicates", "1"], "parameter '--replicates' = 1: must be an integer in [2, inf)"),  # after 55 s of fits
    (["--replicates", "x"], "argument --replicates: invalid int value: 'x'"),
    (["--seed0", "-1"], "parameter '--seed0' = -1: must be an integer in [0, inf)"),
    (["--adam", "-1"], "parameter '--adam' = -1: must be an integer in [0, inf)"),
    (["--jitter", "0"], "parameter '--jitter' = 0: must be in (0, inf)"),
    (["--missing", "1"], "parameter '--missing' = 1: must be in [0, 1)"),
    (["--missing", "nan"], "parameter '--missing' = nan: must be finite, in [0, 1)"),
])
def test_the_script_refuses_a_bad_argument_in_one_line_before_building_the_wall(tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as stop:
        of.main(["--quick", "--out", str(out), *argv])
    captured = capsys.readouterr()
    assert stop.value.code == 2
    assert captured.err.splitlines() == [f"{Path(sys.argv[0]).name}: error: {message}"]
    assert "mesh h=" not in captured.out and not out.exists()


def test_the_fit_programs_hold_no_runtime_guard(setup):
    """The wall's pure methods guard traced parameters with a host callback (`equinox.error_if`), which keeps a
    program out of JAX's persistent cache; the fit's programs are checked on the host and ask for none
    (`check_traced=False`), so their 25-30 s compiles are cached on disk."""
    import jax.numpy as jnp

    from helpers import holds_host_callback as holds_callback

    model, pix, q = setup
    angle, mask = _data(q, pix, 1)
    z, u0 = jnp.asarray(Z0), model.initial_guess(model.params())
    assert not holds_callback(of._field_program, model, of.PatchFit(), pix, z, True, u0)
    _, u, _, tangents = of._field_program(model, of.PatchFit(), pix, z, True, u0)
    angle, mask = jnp.asarray(angle), jnp.asarray(mask)
    assert not holds_callback(of._jacobian_program, model, of.PatchFit(), pix, z, angle, mask, u, tangents)
    assert not holds_callback(of._misfit_program, model, of.PatchFit(), pix, z, angle, mask, u0)
    # the pure method's default, for a caller's own jit
    assert holds_callback(lambda z: model.system_and_params(of.PatchFit()(model, z)[0])[1].E, z)
