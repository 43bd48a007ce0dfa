"""What the wall model takes (found by probing): a scan's every axis, the pure methods' parameters (concrete and
traced), and the shell's flags and loads are read as given or refused by name."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from rhjax.errors import ParameterError
from rhjax.mesh.wall import patch_mesh
from rhjax.scan import batched, run_scan
from rhjax.shell import NewtonOptions, ShellMaterial, pressure_load, solve_shell
from rhjax.spec import specs
from rhjax.wall import PARAM_NAMES, WallParams, shell_point_fn, wall_model

H = 4.0  # the coarse mesh of tests/test_implicit_shell.py and test_wall_fast.py


@pytest.fixture(scope="module")
def model():
    return wall_model(h=H)


# ---------------------------------------------------------------- finding 1: a scan's axes are every WallParams field


def test_a_wall_scan_sets_every_parameter_it_names_as_a_direct_solve_does(model, tmp_path):
    """Found by probing: the scan point read E_ratio and P_ratio only, so a scan along nu gave one alignment all
    along it (direct solves differ by 0.015) and one along radius a KeyError. Every WallParams field a point names
    replaces the base's; the others keep the base's (here E_ratio 0.7, P_ratio 2); the patch radius is morphed on
    the fixed mesh, as `alignment_value` does for that radius."""
    base = model.params(E_ratio=0.7, P_ratio=2.0)
    axes = {"radius": np.array([0.9, 1.1]) * model.R0, "nu": np.array([0.1, 0.3])}
    out = run_scan("radius_nu", shell_point_fn(model, base), axes, tmp_path / "s.h5", progress=False)
    assert out["done"].all() and np.all(out["converged"] == 1)
    for i, radius in enumerate(axes["radius"]):
        for j, nu in enumerate(axes["nu"]):
            theta = base.replace(radius=radius, nu=nu)
            a, u, _ = model.alignment_value(theta)
            assert out["alignment"][i, j] == pytest.approx(a, abs=1e-8), (radius, nu)
            deflection = float(jnp.max(model.positions(u, theta)[:, 2]))
            assert out["max_deflection"][i, j] == pytest.approx(deflection, rel=1e-8), (radius, nu)
    # the axes act: not one value along either
    assert np.min(np.abs(np.diff(out["alignment"], axis=0))) > 1e-3
    assert np.min(np.abs(np.diff(out["alignment"], axis=1))) > 1e-3


def test_a_wall_scan_axis_that_is_no_wall_parameter_or_out_of_range_is_refused_before_any_batch(model, tmp_path):
    """Found by probing: axes `{"radius", "P_ratio"}` ended in a bare `KeyError: 'E_ratio'`. An axis that is no
    WallParams field is refused naming the valid ones, a value out of its range or making a suction naming the
    parameter, all before a batch is computed (no file: the batch of 1.5 would have been written first)."""
    point = shell_point_fn(model)
    path = tmp_path / "s.h5"
    cases = [({"P_ratio": [1.5], "radiu": [2.5]}, "scan axis 'radiu': not a wall parameter; a wall scan's axes are "
                                                  "fields of WallParams: " + ", ".join(PARAM_NAMES)),
             ({"P_ratio": [1.5, 2.0], "nu": [0.2, 0.7]}, r"parameter 'nu\[1\]' = 0.7: must be in \(-1, 0.5\)"),
             ({"P_ratio": [1.5, 2.0], "radius": [2.5, 10.0]}, r"parameter 'radius' = 10: the node morph is valid for"),
             ({"P_ratio": [1.5, 0.3]}, r"parameter 'P_ratio' = 0.3: the patch load must be > 0 MPa"),
             ({"P_ratio": [1.5], "turgor": [0.2, 0.05]}, r"parameter 'turgor' = 0.05: the load \(turgor less")]
    for axes, message in cases:
        with pytest.raises(ParameterError, match=message):
            run_scan("bad", point, axes, path, batch_size=1, progress=False)
        assert not path.exists(), axes
    # the point itself, run by a caller's own batch function, names an unknown key as it is traced
    with pytest.raises(ParameterError, match="scan axis 'nuu': not a wall parameter"):
        batched(point, shard=False)({"nuu": jnp.array([0.2])})
    with pytest.raises(ParameterError, match=r"parameter 'nu' = 0.7"):  # and so does its base
        shell_point_fn(model, WallParams(nu=0.7))


# --------------------------------------------- finding 3: the pure methods check their parameters, traced ones too


@pytest.mark.parametrize("theta, message", [
    (WallParams(E_ratio=-1.0, P_ratio=2.0), r"parameter 'E_ratio' = -1: must be in \[0.001, 1000\]"),
    (WallParams(nu=0.7), r"parameter 'nu' = 0.7: must be in \(-1, 0.5\)"),
    (WallParams(turgor=0.05), r"parameter 'turgor' = 0.05: the load \(turgor less 0.101325 MPa\) must be > 0 MPa"),
    (WallParams(P_ratio=0.3), r"parameter 'P_ratio' = 0.3: the patch load must be > 0 MPa"),
    (WallParams(radius=10.0), r"parameter 'radius' = 10: the node morph is valid for"),
    (WallParams(E_ratio="0.7"), r"parameter 'E_ratio' = '0.7': must be a real number in \[0.001, 1000\]"),
], ids=["E_ratio", "nu", "suction", "patch-suction", "radius", "string"])
def test_the_pure_methods_refuse_what_alignment_value_refuses(model, theta, message):
    """Found by probing: `m.alignment(WallParams(E_ratio=-1, P_ratio=2))` returned 0.6686, `nu = 0.7` a number,
    `m.equilibrium(WallParams(turgor=0.05))` solved a suction, and E_ratio '0.7' was a raw TypeError; only the host
    helpers checked. Every pure method checks its concrete parameters as `alignment_value` does (before any
    solve: these calls take no time)."""
    u = jnp.zeros(model.system.n_free)
    calls = [model.alignment, model.equilibrium, model.shell_params, model.system_for, model.system_and_params,
             model.initial_guess, model.loads, model.nodes, lambda th: model.positions(u, th),
             lambda th: model.alignment_of(u, th), lambda th: model.compression_of(u, th), model.alignment_value]
    for call in calls:
        with pytest.raises(ParameterError, match=message):
            call(theta)


def test_traced_parameters_are_checked_as_the_program_runs_and_derivatives_are_unchanged(model):
    """Found by probing: under a caller's `jit` the values are tracers and nothing was checked (a jitted
    `m.alignment` at E_ratio −1, 0 or 1e6 returned ≈ 0.66; `jax.grad` at P_ratio −3 a number). The pure methods
    guard traced values (`equinox.error_if`): the program stops naming the parameter and its range. A valid point
    gives the host helpers' value and gradient (the guard changes neither)."""
    # one program (value and gradient): every value below is an argument of it
    value = eqx.filter_jit(eqx.filter_value_and_grad(lambda th: model.alignment(th)[0]))
    theta = model.params(E_ratio=0.7, P_ratio=2.0)
    a, g, _, _ = model.alignment_and_grad(theta)
    traced_a, grad = value(theta)
    assert float(traced_a) == pytest.approx(a, abs=1e-10)
    for name in PARAM_NAMES:
        assert float(getattr(grad, name)) == pytest.approx(float(getattr(g, name)), rel=1e-8, abs=1e-14), name
    for kw, message in [
        (dict(E_ratio=-1.0), r"parameter 'E_ratio' must be finite, in \[0.001, 1000\]"),
        (dict(E_ratio=0.0), r"parameter 'E_ratio' must be finite, in \[0.001, 1000\]"),
        (dict(E_ratio=1e6), r"parameter 'E_ratio' must be finite, in \[0.001, 1000\]"),
        (dict(nu=0.7), r"parameter 'nu' must be finite, in \(-1, 0.5\)"),
        (dict(turgor=0.05), r"parameter 'turgor': the load \(turgor less 0.101325 MPa\) must be > 0 MPa"),
        (dict(P_ratio=0.3), r"parameter 'P_ratio': the patch load must be > 0 MPa"),
        (dict(radius=10.0), r"parameter 'radius': the node morph is valid for 1.25 ≤ R ≤ 3.375"),
    ]:
        with pytest.raises(RuntimeError, match=message):
            value(WallParams(**{"E_ratio": 0.7, "P_ratio": 2.0, **kw}))
    with pytest.raises(RuntimeError, match=r"parameter 'P_ratio' must be finite, in \[0.001, 1000\]"):
        jax.grad(lambda P: model.alignment(WallParams(P_ratio=P))[0])(-3.0)
    with pytest.raises(RuntimeError, match=r"parameter 'P_ratio' must be finite"):  # one bad member of a batch
        jax.vmap(lambda P: model.loads(WallParams(P_ratio=P))[1])(jnp.array([2.0, -3.0]))


def test_the_host_helpers_and_scan_programs_hold_no_guard_callback(model):
    """The host helpers and the scan points check their values on the host first and build their programs without
    the guard: its host callback (`error_if`) would keep JAX's persistent cache from writing them."""
    from helpers import holds_host_callback as holds_callback
    from rhjax.wall import _alignment_program, _forward, _gradient_program, _no_fields, _setup_program

    theta = model.params(E_ratio=0.7, P_ratio=2.0)
    fields = _no_fields(model)
    system, params = model._system_and_params(theta)
    _, _, (u, _, tangent, root_tangent) = _forward(model, theta, None, fields, tangent_at_root=True)
    assert not holds_callback(_setup_program, model, theta, fields)
    assert not holds_callback(_alignment_program, model, theta, system, params, u)
    assert not holds_callback(_gradient_program, model, theta, fields, u, tangent, root_tangent)
    assert not holds_callback(shell_point_fn(model), {"E_ratio": jnp.asarray(0.7), "P_ratio": jnp.asarray(2.0)})
    assert holds_callback(model.shell_params, theta)  # a pure method does: the guard of a caller's trace
    for method in (lambda th: model.alignment(th)[0], lambda th: model.equilibrium(th)[0],
                   lambda th: model.alignment_of(u, th)):
        assert holds_callback(method, theta)
    for method in (lambda th: model.alignment(th, check_traced=False)[0],  # the host-checked program's choice
                   lambda th: model.equilibrium(th, check_traced=False)[0],
                   lambda th: model.alignment_of(u, th, check_traced=False),
                   lambda th: model.compression_of(u, th, check_traced=False)):
        assert not holds_callback(method, theta)


# ------------------------------------------------------ finding 4: flags are bools, numbers are numbers, in range


def test_flags_are_bools_and_a_bool_is_no_modulus():
    """Found by probing: `NewtonOptions(verbose="no")` and `pressure_load(..., verbose="no")` printed (a word is
    truthy), `pressure_load(force_follower=1)` was taken, and `ShellMaterial(E=True)` solved a wall of 1 MPa."""
    mesh = patch_mesh(h=H)
    with pytest.raises(ParameterError, match=r"parameter 'verbose' = 'no': must be True or False"):
        NewtonOptions(verbose="no")
    for kw in (dict(verbose="no"), dict(force_follower=1), dict(atmospheric_offset="yes")):
        (name, value), = kw.items()
        with pytest.raises(ParameterError, match=rf"parameter '{name}' = {value!r}: must be True or False"):
            pressure_load(mesh, 0.2, **kw)
    for kw in (dict(E=True), dict(nu=np.array([True])), dict(thickness=False)):
        (name, value), = kw.items()
        with pytest.raises(ParameterError, match=rf"parameter '{name}' = .*: must be a real number"):
            ShellMaterial(**kw)


def test_a_turgor_beyond_the_wall_parameters_range_is_refused_by_pressure_load():
    """Found by probing: `pressure_load(mesh, 1e300)` was taken and `solve_shell` failed with "|r| = inf >
    tolerance inf". Turgor, patch turgor and the patch turgor a ratio makes are held to `WallParams.turgor`'s range."""
    mesh = patch_mesh(h=H)
    hi = specs(WallParams)["turgor"].hi
    assert np.isfinite(hi)
    rng = rf"\(0.101325, {hi:g}\]"
    with pytest.raises(ParameterError, match=rf"parameter 'turgor' = 1e\+300: must be in {rng}"):
        pressure_load(mesh, 1e300)
    with pytest.raises(ParameterError, match=rf"parameter 'patch_turgor' = {1.01 * hi:g}: must be in {rng}"):
        pressure_load(mesh, 0.2, patch_turgor=1.01 * hi)
    with pytest.raises(ParameterError, match=r"parameter 'patch_ratio' = 1e\+300: must be in \(0.506625, 5000\]"):
        pressure_load(mesh, 0.2, patch_ratio=1e300)
    with pytest.raises(ParameterError, match=r"parameter 'patch_ratio' = 1e\+300: must be in \(0, "):
        pressure_load(mesh, 0.2, patch_ratio=1e300, ratio_of="load")
    load = pressure_load(mesh, hi)  # the bound itself is a turgor
    assert float(load.p) == pytest.approx(hi - 0.101325)
    assert pressure_load(mesh, 0.2, patch_ratio=hi / 0.2).info[-2] == ("turgor_ratio", pytest.approx(hi / 0.2))


def test_scan_flags_are_bools(tmp_path):
    """Found by probing: `run_scan(progress="no")` and `run_scan(shard="no")` were taken (as True)."""
    def toy(p):
        return {"f": p["x"] * 2.0}

    for kw in (dict(progress="no"), dict(shard="no")):
        (name, value), = kw.items()
        with pytest.raises(ParameterError, match=rf"parameter '{name}' = 'no': must be True or False"):
            run_scan("t", toy, {"x": [1.0]}, tmp_path / "s.h5", **{"progress": False, **kw})
    assert not (tmp_path / "s.h5").exists()


def test_solve_shell_with_a_bool_modulus_is_refused():
    mesh = patch_mesh(h=H)
    with pytest.raises(ParameterError, match=r"parameter 'E' = True: must be a real number"):
        solve_shell(mesh, ShellMaterial(E=True), pressure_load(mesh, 0.2))
