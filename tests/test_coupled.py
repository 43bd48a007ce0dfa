"""The coupled chain auxin → ROP → wall (rhjax.coupled): patch location, stress rules, end-to-end gradients.

Fast tier: one coarse model (h = 4 µm wall, ~540 triangles) and one compiled value-and-gradient program:
every value below, the FD values included, comes from it (`_run`).
"""

import numpy as np
import pytest
from helpers import fd_check

from rhjax.coupled import CoupledParams, coupled_model

H, GRADING = 4.0, 2.0
FD_STEPS = {"s_in": 1e-5, "k2": 1e-6, "E_ratio": 1e-4, "P_ratio": 1e-4, "Ra_half": 1e-4}


@pytest.fixture(scope="module")
def model():
    return coupled_model(H, GRADING)


def _run(model, theta):
    """`(out, out_uniform)` as `CoupledModel.run`, from the value-and-gradient program (one compile)."""
    return tuple(model.value_and_grad(th)[2] for th in (theta, theta.replace(E_ratio=1.0, P_ratio=1.0)))


@pytest.fixture(scope="module")
def rop_peak(model):
    from rhjax.analysis.peaks import rop_metrics

    Ra, Ri = (np.asarray(v) for v in model.y0)
    return rop_metrics(model.cell, Ra, Ri, np.asarray(model.auxin_of(model.base)))


def test_patch_is_where_rop_puts_it(model, rop_peak):
    """The found patch against two independent references from the same active ROP `out.Ra`.

    1. The formula (coupled.py docstring, steps 3, 4 and 6), recomputed on the host from the cell and wall
       meshes: Nadaraya-Watson interpolation to the wall centroids with ℓ = sqrt(mean compartment area) and the
       map x_cell = (x_wall + 40)/s, y_cell = (y_wall + 10)/s, s = 80/12.8 µm per unit; s_e = sigmoid((Ra_e −
       Ra_half)/Ra_width); centre Σ A s x / Σ A s, radius sqrt(Σ A s / π). Same formula: to 1e-9 relative.
    2. Physics, not the formula: the centre lies within 1 µm of the ROP peak (the centroid of the compartment
       of highest Ra, known to ± half a compartment, 2.37/2 µm; measured 0.71 µm), and the radius is
       1.0-1.2 × the equivalent-circle radius of the compartments with Ra > Ra_half (measured 5.636 vs
       5.109 µm, +10.3 %: the kernel, one compartment wide, spreads a peak 5× above Ra_half outward, and the
       sigmoid's tails add area).

    Found by a mutation audit: the former bounds (centre within 0.05 × 80 µm = 4 µm, radius in (1, 6) µm, true
    5.64) passed a centre moved by 2 µm and a radius × 0.8."""
    theta = CoupledParams(E_ratio=0.7)
    out, _ = _run(model, theta)
    ax, lat = model.axial_lateral(out.center)
    assert rop_peak["rop_peaks"] >= 1
    assert ax < 0.4  # basal
    assert abs(lat - 0.5) < 0.05  # central
    assert 1.0 < float(out.radius) < 6.0  # annulus R..1.5R stays inside the 20 µm wide wall

    cell, wall = model.cell, model.wall
    Ra = np.asarray(out.Ra)
    np.testing.assert_array_equal(Ra, np.asarray(model.y0[0]))  # E_ratio moves no ROP: the fixture's pattern
    scale = 80.0 / 12.8
    assert cell.length == 12.8 and cell.width == 3.2
    xc = np.column_stack([(wall.centroids[:, 0] + 40.0) / scale, (wall.centroids[:, 1] + 10.0) / scale])
    ell = np.sqrt(np.mean(cell.area))
    K = cell.area[None, :] * np.exp(-0.5 * np.sum((xc[:, None] - cell.centroids[None]) ** 2, axis=-1) / ell**2)
    Ra_tri = (K / K.sum(axis=1, keepdims=True)) @ Ra
    np.testing.assert_allclose(np.asarray(out.Ra_tri), Ra_tri, rtol=1e-9)
    s = 1.0 / (1.0 + np.exp(-(Ra_tri - float(theta.Ra_half)) / float(theta.Ra_width)))
    np.testing.assert_allclose(np.asarray(out.s), s, rtol=1e-9, atol=1e-12)
    w = wall.areas * s
    centre, radius = (w[:, None] * wall.centroids).sum(axis=0) / w.sum(), np.sqrt(w.sum() / np.pi)
    np.testing.assert_allclose(np.asarray(out.center), centre, rtol=0, atol=1e-9 * 80.0)
    assert float(out.radius) == pytest.approx(radius, rel=1e-9)

    peak = cell.centroids[np.argmax(Ra)] * scale - np.array([40.0, 10.0])  # the peak on the wall (µm)
    assert np.hypot(*(np.asarray(out.center) - peak)) < 1.0, (np.asarray(out.center), peak)
    above = Ra > float(theta.Ra_half)
    r_above = np.sqrt(cell.area[above].sum() * scale**2 / np.pi)
    assert 1.0 < float(out.radius) / r_above < 1.2, (float(out.radius), r_above)


@pytest.mark.parametrize("kw, sign", [(dict(E_ratio=0.7), -1), (dict(E_ratio=1.3), +1), (dict(P_ratio=2.0), +1)],
                         ids=["soft", "stiff", "pressure"])
def test_stress_rules_as_hand_placed_patch(model, kw, sign):
    out, uni = _run(model, CoupledParams(**kw))
    d = float(out.alignment) - float(uni.alignment)
    assert sign * d > 0.005, (kw, float(out.alignment), float(uni.alignment))


def test_gradients_match_central_differences(model):
    """End-to-end gradient through auxin, the ROP custom_root and the shell custom_vjp (rel err <= 1e-5)."""
    theta = CoupledParams(E_ratio=1.3, P_ratio=1.5)
    a, g, _ = model.value_and_grad(theta)
    f = lambda th: model.value_and_grad(th)[0]  # noqa: E731
    fd_check(f, theta, eps=FD_STEPS, rtol=1e-5, atol=1e-9, derivative=g, order=4)  # O(h^4) central difference


def test_auxin_path_matches_auxin_equilibrium(model):
    from rhjax.rop.auxin import AuxinParams, auxin_equilibrium

    A = auxin_equilibrium(model.cell, AuxinParams(s_in=0.3))
    np.testing.assert_allclose(np.asarray(model.auxin_of(CoupledParams(s_in=0.3))), np.asarray(A), rtol=1e-12)


@pytest.mark.slow
def test_scenes_run_and_save(tmp_path):
    from rhjax.scenes.run import run_scene

    res = {}
    for name in ("coupled-soft", "coupled-stiff", "coupled-pressure"):
        r = run_scene(name, quick=True)
        r.save(tmp_path / f"{name}.h5")
        assert (tmp_path / f"{name}.png").exists()
        res[name] = r.metrics
    assert res["coupled-soft"]["radial_alignment"] < res["coupled-soft"]["radial_alignment_uniform"]
    assert res["coupled-stiff"]["radial_alignment"] > res["coupled-stiff"]["radial_alignment_uniform"]
    assert res["coupled-pressure"]["radial_alignment"] > res["coupled-pressure"]["radial_alignment_uniform"]
    for m in res.values():
        assert abs(m["patch_axial"] - m["rop_peak_axial"]) < 0.05
        assert m["valid"] == 1.0 and m["annulus_compression"] == 0.0


# ------------------------------------------------------------------ found by probing the API (2026-12-25)

@pytest.mark.parametrize("theta, message", [
    (dict(Ra_half=1e6), r"no ROP patch switches the wall: the switch s lies in \[0, 0\].*Ra_half = 1e\+06"),
    (dict(k2=0.0), r"no ROP patch switches the wall"),  # no ROP peak: s ≈ 2e-4 everywhere (a phantom patch before)
    # a switch so wide that s = 0.5 ± 2e-12 everywhere: its 'patch' was half the wall (R = 16 µm), alignment -0.53
    (dict(Ra_width=1e12), r"no ROP patch switches the wall: the switch s lies in \[0.5, 0.5\] .* span of at least 1/2"),
])
def test_a_chain_without_a_patch_says_so_instead_of_returning_nan(theta, message):
    from rhjax.coupled import CoupledParams, coupled_model
    from rhjax.errors import ParameterError

    model = coupled_model(h=5.0)
    with pytest.raises(ParameterError, match=message):
        model.run(CoupledParams(**theta))
    with pytest.raises(ParameterError, match=message):
        model.value_and_grad(CoupledParams(**theta))


@pytest.mark.parametrize("theta, message", [
    (dict(turgor=0.1), r"parameter 'turgor' = 0.1: the load \(turgor less 0.101325 MPa\) must be > 0 MPa, found -0.001325"),
    (dict(P_ratio=0.3), r"parameter 'P_ratio' = 0.3: the patch load must be > 0 MPa, found -0.041325 \(the patch turgor "
                        r"less 0.101325 MPa\); P_ratio must be > 0.506625 at this turgor"),
])
def test_the_chain_refuses_a_suction_as_the_wall_does(theta, message):
    from rhjax.coupled import CoupledParams, coupled_model
    from rhjax.errors import ParameterError

    model = coupled_model(h=5.0)
    with pytest.raises(ParameterError, match=message):
        model.run(CoupledParams(**theta))
    with pytest.raises(ParameterError, match=r"CoupledModel.run: parameter 'theta' must be a CoupledParams, got dict"):
        model.run({"E_ratio": 0.7})


def test_a_compressed_annulus_is_flagged_in_the_chain_as_in_the_wall():
    """ν = -0.99 puts the annulus in compression: the chain returned alignments 1.66 (scene: uniform -3.68,
    sharp 3.11) as valid results (found by probing). The model warns, its output carries the share, and the
    scene marks the run invalid; a wall in tension does neither."""
    import warnings

    from rhjax.coupled import CoupledParams, coupled_model

    model = coupled_model(h=5.0)
    with pytest.warns(RuntimeWarning, match=r"% of the alignment annulus is in compression .* ν = -0.99"):
        a, _, out = model.value_and_grad(CoupledParams(E_ratio=0.7, nu=-0.99))
    assert not -1.0 <= a <= 1.0 and float(out.compressed) > 0.1
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        a, _, out = model.value_and_grad(CoupledParams(E_ratio=0.7))
    assert -1.0 <= a <= 1.0 and float(out.compressed) == 0.0


def test_the_chain_s_host_helpers_check_their_arguments():
    """Found by probing: a dict, a negative modulus, repeat = 0 (inf timings) and an array value went through."""
    from rhjax.errors import ParameterError

    model = coupled_model(h=5.0)
    with pytest.raises(ParameterError, match=r"CoupledModel.timed_parts: parameter 'theta' must be a CoupledParams"):
        model.timed_parts({"E_ratio": 0.7})
    with pytest.raises(ParameterError, match=r"parameter 'E_ratio' = -5: must be in"):
        model.timed_parts(CoupledParams(E_ratio=-5.0))
    with pytest.raises(ParameterError, match=r"parameter 'repeat' = 0: must be an integer in \[1, inf\)"):
        model.timed_parts(CoupledParams(), repeat=0)
    with pytest.raises(ParameterError, match=r"parameter 'E_ratio' has shape \(2,\): a CoupledParams holds one value"):
        model.value_and_grad(CoupledParams(E_ratio=np.array([0.7, 0.8])))
    with pytest.raises(ParameterError, match=r"sharp_alignment: parameter 'out' must be a CoupledOutput, got NoneType"):
        model.sharp_alignment(None, CoupledParams())


def test_a_new_parameter_value_of_the_chain_compiles_nothing():
    """The compressed-annulus output joined the one value-and-gradient program: new values of the chain's
    parameters (and a compressed wall's warning) still run it without a compile."""
    import warnings

    from helpers import count_compiles

    model = coupled_model(h=5.0)
    model.value_and_grad(CoupledParams(E_ratio=0.7))
    with count_compiles() as compiles, warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for theta in (CoupledParams(E_ratio=0.8, P_ratio=1.5), CoupledParams(k2=0.0151), CoupledParams(nu=-0.99)):
            model.value_and_grad(theta)
    assert compiles == [], compiles


def test_another_model_on_the_same_meshes_runs_the_same_programs():
    """Found by probing: the model held its reference solve's measured time as a static field, so every model
    object keyed programs of its own: `coupled_model(5.0, 2.0, 286, 0)` after `coupled_model(h=5.0)` (two
    cache entries, one per spelling, before `rhjax.errors.cached` bound the arguments) compiled the value-and-
    gradient program again (~20 s), and `run_scene("coupled-soft", {"h": 5.0})` three more programs. Now the
    spellings give one object, and even a model built anew on the same meshes compiles nothing."""
    import warnings

    from helpers import count_compiles

    from rhjax.coupled import CoupledModel

    model = coupled_model(h=5.0)
    assert coupled_model(5.0, 2.0, 286, 0) is model
    theta = CoupledParams(E_ratio=0.7)
    a, _, _ = model.value_and_grad(theta)
    other = CoupledModel(h=5.0, grading=2.0)  # not cached: a second object, its own measured reference time
    assert other is not model
    with count_compiles() as compiles, warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        b, _, _ = other.value_and_grad(theta)
    assert compiles == [], compiles
    assert b == pytest.approx(a, abs=1e-12)


def test_the_chain_checks_traced_parameters_but_its_own_programs_hold_no_callback(model):
    """`evaluate` under a caller's `jit` stops at a parameter out of its range (it returned a number at
    E_ratio = -1, found by probing); the host helpers' programs, whose values were checked on the host, hold no
    such check: its host callback (`equinox.error_if`) would keep JAX's persistent cache from writing them."""
    import jax

    from helpers import holds_host_callback as holds_callback
    from rhjax.coupled import _evaluate_program, _rop_part, _value_and_grad_program

    theta = CoupledParams(E_ratio=0.7)
    for program in (_evaluate_program, _value_and_grad_program, _rop_part):
        assert not holds_callback(program, model, theta), program.__name__
    assert holds_callback(lambda th: model.evaluate(th, uniform=False).alignment, theta)
    with pytest.raises(Exception, match=r"parameter 'E_ratio' must be finite, in"):
        jax.jit(lambda e: model.evaluate(CoupledParams(E_ratio=e), uniform=False).alignment)(-1.0)
    # in its range but below 1 atm: a negative load (the host's check and the wall's guard refuse it)
    with pytest.raises(Exception, match=r"turgor"):
        jax.jit(lambda t: model.evaluate(CoupledParams(turgor=t), uniform=False).alignment)(0.08)
    with pytest.raises(Exception, match=r"s_in"):  # guarded once, by the chain's own parameters
        jax.jit(lambda v: model.evaluate(CoupledParams(s_in=v), uniform=False).alignment)(-0.1)
