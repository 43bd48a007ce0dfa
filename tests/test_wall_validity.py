"""Physically dubious wall results carry a warning (issue 14): strains past the small-strain SVK range, balloons."""

import types

import numpy as np
import pytest

from rhjax import ShellMaterial, patch_mesh, run_scene
from rhjax.scenes.shell import MAX_VALID_STRAIN, _max_strain, _validity


MATERIAL = ShellMaterial(100.0, 0.2, 0.5)


def _solution(mesh, x):
    return types.SimpleNamespace(x=x)


def _lifted(mesh, stretch=1.0, bulge=0.0):
    X = np.asarray(mesh.nodes)
    r2 = np.sum(X * X, axis=1)
    w = bulge * np.clip(1.0 - r2 / r2.max(), 0.0, None)
    return np.column_stack([stretch * X, w])


def test_uniform_stretch_strain_is_the_green_lagrange_value():
    mesh = patch_mesh(h=4.0)
    s = 1.05
    strain = _max_strain(mesh, _solution(mesh, _lifted(mesh, s)))
    assert strain == pytest.approx(0.5 * (s * s - 1.0), rel=1e-12)
    metrics, warning = _validity(mesh, _solution(mesh, _lifted(mesh, s)), MATERIAL)
    assert metrics["valid"] == 1.0 and warning == "" and metrics["annulus_compression"] == 0.0


def test_large_strain_and_balloon_are_flagged_with_the_reason():
    mesh = patch_mesh(h=4.0)
    metrics, warning = _validity(mesh, _solution(mesh, _lifted(mesh, 1.3)), MATERIAL)
    assert metrics["valid"] == 0.0 and metrics["max_strain"] > MAX_VALID_STRAIN
    assert "exceeds the small-strain range of the St Venant-Kirchhoff law (0.1)" in warning
    metrics, warning = _validity(mesh, _solution(mesh, _lifted(mesh, 1.0, bulge=15.0)), MATERIAL)
    assert metrics["valid"] == 0.0
    assert "larger than half the wall's width (10 µm)" in warning


def test_a_wall_too_thick_for_a_thin_shell_is_flagged():
    """Found rerunning the hard-case table: at t = 100 µm (the range's top) on a 20 µm wall the membrane stress
    is at round-off and its alignment moved between runs of one code (0.84-0.87), yet the run said valid = 1. A
    wall thicker than a tenth of its width is flagged now; the paper's 0.5 µm and the 2 µm plate limit are not."""
    from rhjax.scenes.shell import MAX_THICKNESS_RATIO

    mesh = patch_mesh(h=4.0)
    flat = _solution(mesh, _lifted(mesh, 1.001))
    for t in (0.5, 2.0):
        metrics, warning = _validity(mesh, flat, ShellMaterial(100.0, 0.2, t))
        assert metrics["valid"] == 1.0 and warning == ""
    assert MAX_THICKNESS_RATIO * 20.0 == 2.0
    metrics, warning = _validity(mesh, flat, ShellMaterial(100.0, 0.2, 2.5))
    assert metrics["valid"] == 0.0
    assert "thickness 2.5 µm is more than 0.1 of the wall's width (20 µm): a block, not a thin shell" in warning


def test_an_annulus_in_compression_is_flagged():
    """(σ_rr − σ_θθ)/(σ_rr + σ_θθ) measures direction only in tension: a uniformly shrunk wall is compressed
    everywhere, and the result is marked invalid with the reason."""
    mesh = patch_mesh(h=4.0)
    metrics, warning = _validity(mesh, _solution(mesh, _lifted(mesh, 0.98)), MATERIAL)
    assert metrics["annulus_compression"] == pytest.approx(1.0) and metrics["valid"] == 0.0
    assert "100 % of the alignment annulus is in compression" in warning


def test_a_strongly_auxetic_wall_is_not_reported_as_a_valid_alignment():
    """ν = −0.999 (allowed: the range is (−1, 0.5)) puts part of the annulus in compression and the metric
    left [−1, 1] (2.35 on fig3b --quick) while the run said valid = 1 (found by probing the API)."""
    with pytest.warns(UserWarning, match="of the alignment annulus is in compression"):
        res = run_scene("fig3b", {"nu": -0.999}, quick=True)
    assert res.metrics["annulus_compression"] > 0 and res.metrics["valid"] == 0.0
    assert run_scene("fig3b", quick=True).metrics["annulus_compression"] == 0.0


def test_the_wall_model_warns_when_its_alignment_is_no_measure_of_direction():
    import warnings

    import rhjax

    model = rhjax.wall_model(h=5.0)
    with pytest.warns(RuntimeWarning, match=r"% of the alignment annulus is in compression .*ν = -0.999"):
        model.alignment_value(model.params(nu=-0.999, E_ratio=0.7))
    with pytest.warns(RuntimeWarning, match="in compression"):
        model.alignment_and_grad(model.params(nu=-0.999, E_ratio=0.7))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the paper's walls are in tension: no warning
        model.alignment_and_grad(model.params(E_ratio=0.7))


def test_thick_and_stiff_walls_converge_at_the_round_off_floor():
    """Thick (20, 100 µm: the range's top) and stiff (1e6, 1e7 MPa: the range's top) walls: the residual's
    round-off floor (≈ 3e-11 – 1e-7 µN) sits above rtol·‖f_ext‖ and every Newton step there is ≈ 0.75 ulp of the
    positions; they failed after the whole load continuation before the floor test (found by probing the API).
    Where the deflection is far below the thickness the plate is linear (Kirchhoff): w ∝ p / (E t³)."""
    from rhjax.shell import ShellMaterial, pressure_load, solve_shell

    mesh = patch_mesh(h=5.0)

    def w_max(E, t):
        sol = solve_shell(mesh, ShellMaterial(E, 0.2, t), pressure_load(mesh, 0.2))
        w = np.asarray(sol.x)[:, 2]
        assert np.all(np.isfinite(w))
        return float(w.max())

    assert w_max(100.0, 100.0) / w_max(100.0, 20.0) == pytest.approx((20.0 / 100.0) ** 3, rel=0.01)
    assert w_max(1e7, 0.5) / w_max(1e6, 0.5) == pytest.approx(0.1, rel=0.01)
