"""Bad input gets one clear error naming the parameter and the allowed range, before any tracing.

One test (or one parametrised test) per class of bad input of issue 6; every test asserts the
message, not only the exception type. The command-line classes also run `python -m rhjax.cli` and
check exit status 2, the message and the absence of a Python traceback.

"""

import dataclasses
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from rhjax.errors import MeshError, ParameterError, StabilityError, check_array
from rhjax.scenes.registry import get_scene
from rhjax.shell import ShellMaterial, pressure_load, solve_shell
from rhjax.shell.energy import validate_material
from rhjax.scenes.run import run_scene
from rhjax.mesh.wall import check_mesh, patch_mesh

NAN, INF = float("nan"), float("inf")


@pytest.fixture(scope="module")
def wall():
    return patch_mesh(20.0, 2.5, h=4.0)


@pytest.fixture(scope="module")
def cell():
    from rhjax.mesh.cell import cell_mesh

    return cell_mesh(n_compartments=40, aspect=2.0)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "rhjax.cli", *args], capture_output=True, text=True, timeout=300)


def _assert_cli_error(proc, pattern):
    import re

    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert re.search(pattern, proc.stderr), proc.stderr[-2000:]
    assert proc.stderr.startswith("rhjax: error: ") or "\nrhjax: error: " in proc.stderr


# ------------------------------------------------------------------ moduli: negative or zero E, E_ratio


@pytest.mark.parametrize(
    "E, message",
    [
        (0.0, r"parameter 'E' = 0: must be in \(0, inf\)"),
        (-5.0, r"parameter 'E' = -5: must be in \(0, inf\)"),
        (np.array([100.0, 100.0, -1.0]), r"parameter 'E\[2\]' = -1: must be in \(0, inf\)"),
    ],
)
def test_nonpositive_modulus_names_parameter_and_range(E, message):
    with pytest.raises(ParameterError, match=message):
        validate_material(E, 0.2, 0.5)


def test_nonpositive_patch_modulus_and_thickness(wall):
    with pytest.raises(ParameterError, match=r"parameter 'E' = -5: must be in \(0, inf\)"):
        ShellMaterial.with_patch(wall, 100.0, -5.0, 0.2, 0.5)
    with pytest.raises(ParameterError, match=r"parameter 'thickness' = 0: must be in \(0, inf\)"):
        validate_material(100.0, 0.2, 0.0)


@pytest.mark.parametrize(
    "scene, item, message",
    [
        ("uniform", "E=0", r"parameter 'E' = 0: must be in \(0, 1e\+07\]"),
        ("fig3b", "E_ratio=0", r"parameter 'E_ratio' = 0: must be in \[0.001, 1000\]"),
        ("fig3b", "E_ratio=-0.7", r"parameter 'E_ratio' = -0.7: must be in \[0.001, 1000\]"),
        ("uniform", "thickness=0", r"parameter 'thickness' = 0: must be in \[0.001, 100\]"),
        ("fig2b", "r=0", r"parameter 'r' = 0: must be in \(0, 1e\+06\]"),
    ],
)
def test_scene_moduli_ranges(scene, item, message):
    with pytest.raises(ParameterError, match=message):
        get_scene(scene).parse_overrides([item])


def test_a_scene_s_patch_suction_names_P_ratio():
    """0.4 × 0.2 MPa is below 1 atm: the patch would suck. The scene named pressure_load's internal
    'patch_ratio' (found by probing); now its own parameter and the least value at this turgor."""
    with pytest.raises(ParameterError, match=r"parameter 'P_ratio' = 0.4: .* P_ratio must be > 0.506625 at this turgor"):
        run_scene("fig4a", {"P_ratio": 0.4}, quick=True)


def test_flags_and_search_settings_are_checked_before_a_solve():
    """Found by probing: threshold ftol=None failed at its first comparison (raw TypeError); throw="no" and
    run_scene(quick="no") were taken as true; numpy's True_ for a bool setting was refused; fig3d with
    E_ratio 2.5 failed after two solves naming 'E' = -50 (its mirrored patch 2 - E_ratio)."""
    import rhjax
    from rhjax.threshold import threshold_curve, threshold_pressure

    model = rhjax.wall_model(h=5.0)
    with pytest.raises(ParameterError, match=r"parameter 'ftol' = None: must be a real number"):
        threshold_pressure(0.7, model=model, ftol=None)
    with pytest.raises(ParameterError, match=r"parameter 'throw' = 'no': must be True or False"):
        threshold_pressure(0.7, model=model, throw="no")
    with pytest.raises(ParameterError, match=r"parameter 'progress' = 'no': must be True or False"):
        threshold_curve([0.7], model=model, progress="no")
    with pytest.raises(ParameterError, match=r"parameter 'quick' = 'no': must be True or False"):
        run_scene("uniform", quick="no")
    assert get_scene("uniform").resolve({"atm_offset": np.True_}, quick=True)["atm_offset"] is True
    with pytest.raises(ParameterError, match=r"parameter 'E_ratio' = 2.5: scene 'fig3d' also solves the mirrored "
                                             r"patch 2 - E_ratio, so E_ratio must be in \[0.001, 1.999\]"):
        run_scene("fig3d", {"E_ratio": 2.5, "h": 5.0}, quick=True)


def test_the_sweep_legend_names_the_e_ratio_that_was_run(tmp_path, monkeypatch):
    """fig4d run at E_ratio 0.5 was labelled 'patch E ratio 0.7' (the scene's value; found by probing)."""
    import rhjax.plot as plot

    labels = []
    real = plot._sweep_panel
    monkeypatch.setattr(plot, "_sweep_panel", lambda ax, sw, e: (labels.append(e), real(ax, sw, e)))
    run_scene("fig4d", {"E_ratio": 0.5, "h": 5.0, "sweep_points": 2}, quick=True).save(tmp_path / "f.h5")
    assert labels == [0.5]


def test_cli_zero_modulus_exits_2_without_traceback():
    _assert_cli_error(_cli("run", "fig3b", "--set", "E_ratio=0"), r"parameter 'E_ratio' = 0: must be in \[0.001, 1000\]")


# ------------------------------------------------------------------------------ Poisson ratio in (-1, 0.5)


@pytest.mark.parametrize("nu", [0.5, -1.0, 0.7, -3.0])
def test_poisson_ratio_outside_open_interval(nu):
    with pytest.raises(ParameterError, match=rf"parameter 'nu' = {nu:g}: must be in \(-1, 0.5\)"):
        validate_material(100.0, nu, 0.5)
    with pytest.raises(ParameterError, match=rf"parameter 'nu' = {nu:g}: must be in \(-1, 0.5\)"):
        get_scene("uniform").resolve({"nu": nu})


def test_cli_poisson_ratio_exits_2_without_traceback():
    _assert_cli_error(_cli("run", "uniform", "--set", "nu=0.5"), r"parameter 'nu' = 0.5: must be in \(-1, 0.5\)")


# ------------------------------------------------------------------------------------ non-finite values


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda m: validate_material(NAN, 0.2, 0.5), r"parameter 'E' = nan: must be finite, in \(0, inf\)"),
        (lambda m: validate_material(100.0, 0.2, INF), r"parameter 'thickness' = inf: must be finite, in \(0, inf\)"),
        (lambda m: pressure_load(m, INF), r"parameter 'turgor' = inf: must be finite, in \(0.101325, 1000\]"),
        (lambda m: pressure_load(m, 0.2, patch_ratio=NAN), r"parameter 'patch_ratio' = nan: must be finite"),
        (lambda m: patch_mesh(20.0, NAN, h=4.0), r"parameter 'radius' = nan: must be finite, in \(0, inf\)"),
        (lambda m: patch_mesh(20.0, 2.5, h=INF), r"parameter 'h' = inf: must be finite, in \(0, 5\]"),
    ],
)
def test_nonfinite_floats_in_shell_api(wall, call, message):
    with pytest.raises(ParameterError, match=message):
        call(wall)


def test_nonfinite_floats_in_rop_api(cell):
    from rhjax.rop.auxin import AuxinParams, auxin_equilibrium
    from rhjax.mesh.cell import cell_mesh
    from rhjax.rop import RopParams, solve_rop

    with pytest.raises(ParameterError, match=r"parameter 'k2' = nan: must be finite, in \[0, 1e\+06\]"):
        solve_rop(cell, 1.2, RopParams(k2=NAN), t_max=1.0)
    with pytest.raises(ParameterError, match=r"parameter 'dt' = nan: must be finite, in \(0, inf\)"):
        solve_rop(cell, 1.2, RopParams(), dt=NAN, t_max=1.0)
    with pytest.raises(ParameterError, match=r"parameter 't_max' = inf: must be finite, in \(0, inf\)"):
        solve_rop(cell, 1.2, RopParams(), t_max=INF)
    with pytest.raises(ParameterError, match=r"parameter 'D_a' = inf: must be finite, in \[0, 1e\+06\]"):
        auxin_equilibrium(cell, AuxinParams(D_a=INF))
    with pytest.raises(ParameterError, match=r"parameter 'aspect' = nan: must be finite, in \(0, 1000\]"):
        cell_mesh(40, NAN)
    # numpy's bool_ has a shape and a dtype like a 0-d number, and True read as aspect 1 (found by probing)
    with pytest.raises(ParameterError, match=r"parameter 'aspect' = np.True_: must be a real number"):
        cell_mesh(40, np.bool_(True))
    with pytest.raises(ParameterError, match=r"parameter 'n_compartments' = np.True_: must be an integer"):
        cell_mesh(np.bool_(True), 2.0)
    with pytest.raises(ParameterError, match=r"parameter 'n_compartments' = nan: must be an integer"):
        cell_mesh(np.float64("nan"), 2.0)  # int(nan) raised a raw ValueError (a 0-d number is read as its value)


@pytest.mark.parametrize("item, name", [("k2=nan", "k2"), ("D2=inf", "D2"), ("t_max=-inf", "t_max"), ("k1=1e999", "k1")])
def test_nonfinite_set_values_rop(item, name):
    with pytest.raises(ParameterError, match=rf"parameter '{name}' = -?(nan|inf): must be finite, in"):
        get_scene("fig2a").parse_overrides([item])


@pytest.mark.parametrize("item, name", [("E=inf", "E"), ("nu=nan", "nu"), ("turgor=nan", "turgor")])
def test_nonfinite_set_values_shell(item, name):
    with pytest.raises(ParameterError, match=rf"parameter '{name}' = (nan|inf): must be finite, in"):
        get_scene("fig4b").parse_overrides([item])


def test_cli_nonfinite_exits_2_without_traceback():
    _assert_cli_error(_cli("run", "fig2b", "--set", "k2=inf"), r"parameter 'k2' = inf: must be finite, in \[0, 1e\+06\]")


# ------------------------------------------------------------------------------ patch outside the domain


@pytest.mark.parametrize(
    "radius, annulus, message",
    [
        (10.0, None, r"parameter 'radius' = 10: the patch must lie inside the wall, radius in \(0, 9\)"),
        (9.5, None, r"parameter 'radius' = 9.5: the patch must lie inside the wall, radius in \(0, 9\)"),
        (7.0, 1.5, r"parameter 'radius' = 7: the alignment annulus circle 1.5·R = 10.5 must lie inside the wall "
                   r"\(< 9\), so radius must be in \(0, 6\)"),
        (-1.0, 1.5, r"parameter 'radius' = -1: must be in \(0, inf\)"),
    ],
)
def test_patch_outside_domain(radius, annulus, message):
    with pytest.raises(ParameterError, match=message):
        patch_mesh(20.0, radius, h=4.0, grading=4.0, annulus_ratio=annulus)


def test_scene_patch_outside_domain_before_meshing():
    with pytest.raises(ParameterError, match=r"parameter 'radius' = 12: the patch must lie inside the wall"):
        run_scene("fig3b", {"radius": 12.0}, quick=True)


def test_cli_patch_outside_domain_exits_2_without_traceback():
    _assert_cli_error(_cli("run", "fig3b", "--quick", "--set", "radius=9.8"),
                      r"parameter 'radius' = 9.8: the patch must lie inside the wall, radius in \(0, 9.5\)")


# ------------------------------------------------------------- degenerate / inverted triangles, empty meshes


def test_inverted_triangle(wall):
    tri = wall.triangles.copy()
    tri[3] = tri[3][[0, 2, 1]]
    bad = dataclasses.replace(wall, triangles=tri)
    with pytest.raises(MeshError, match=r"1 inverted \(clockwise, negative area; first: triangle 3\) triangles; "
                                        r"every triangle must be counter-clockwise with positive area"):
        check_mesh(bad)
    # The solver refuses it as well, before anything is traced, with check_mesh's message (it runs check_mesh).
    with pytest.raises(MeshError, match=r"1 inverted \(clockwise, negative area; first: triangle 3\) triangles"):
        solve_shell(bad, ShellMaterial(), pressure_load(wall, 0.2))


def test_degenerate_triangle(wall):
    nodes = wall.nodes.copy()
    a, b, c = wall.triangles[5]
    nodes[c] = 0.5 * (nodes[a] + nodes[b])  # collinear corners: zero area
    with pytest.raises(MeshError, match=r"degenerate \(zero area; first: triangle 5\)"):
        check_mesh(dataclasses.replace(wall, nodes=nodes))


def test_empty_mesh(wall):
    empty = dataclasses.replace(wall, nodes=np.zeros((0, 2)), triangles=np.zeros((0, 3), np.int64),
                                fixed=np.zeros(0, bool), opposite=np.zeros((0, 3), np.int64), region=np.zeros(0, np.int64))
    with pytest.raises(MeshError, match=r"is empty \(0 nodes, 0 triangles\): need at least 3 nodes and 1 triangle"):
        check_mesh(empty)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda m: dict(nodes=np.zeros((m.n_nodes, 3))), r"nodes must be \(N, 2\) and triangles \(T, 3\), got"),
        (lambda m: dict(triangles=m.triangles.astype(float)), r"triangles must be integer node indices, got dtype float64"),
        (lambda m: dict(triangles=np.where(m.triangles == 0, m.n_nodes + 4, m.triangles)),
         r"triangle node indices must be in \[0, \d+\], got \[\d+, \d+\]"),
        (lambda m: dict(nodes=np.where(np.arange(m.n_nodes)[:, None] == 3, np.nan, m.nodes)), r"1 nodes are not finite"),
        (lambda m: dict(fixed=m.fixed[:-1]), r"fixed must be \(\d+,\), region \(\d+,\), opposite"),
    ],
)
def test_malformed_mesh_arrays(wall, change, message):
    with pytest.raises(MeshError, match=message):
        check_mesh(dataclasses.replace(wall, **change(wall)))


# ----------------------------------------------------------------------- unknown scene names or parameters


def test_unknown_scene_and_parameter_in_api():
    with pytest.raises(ParameterError, match=r"unknown scene 'fig9'; known scenes: fig2a, "):
        run_scene("fig9")
    with pytest.raises(ParameterError, match=r"unknown parameter 'E' for scene 'fig2a'; valid names: .*k2"):
        run_scene("fig2a", {"E": 1.0})
    with pytest.raises(ParameterError, match=r"unknown parameter 'k2' for scene 'fig3b'; valid names: .*E_ratio"):
        get_scene("fig3b").resolve({"k2": 0.1})


def test_cli_unknown_scene_and_parameter_exit_2_without_traceback():
    # (`tests/test_cli.py` runs the ROP scene; this is the shell side.)
    _assert_cli_error(_cli("run", "fig3b", "--set", "k2=0.1"), r"unknown parameter 'k2' for scene 'fig3b'")


# --------------------------------------------------------------------------------- malformed --set values


@pytest.mark.parametrize(
    "scene, item, message",
    [
        ("fig2a", "k2=", r"parameter 'k2': cannot read '' as float"),
        ("fig2a", "=3", r"unknown parameter '' for scene 'fig2a'"),
        ("fig2a", "k2=1,5", r"parameter 'k2': cannot read '1,5' as float"),
        ("fig2a", "mesh_seed=1e3", r"parameter 'mesh_seed': cannot read '1e3' as int"),
        ("fig3b", "atm_offset=maybe", r"parameter 'atm_offset': cannot read 'maybe' as bool"),
        ("fig3b", "geometry=disc", r"parameter 'geometry' = 'disc': must be one of \['patch', 'rect'\]"),
        ("fig3b", "sweep_points=1", r"parameter 'sweep_points' = 1: must be an integer in \[2, 200\]"),
    ],
)
def test_malformed_set_values(scene, item, message):
    with pytest.raises(ParameterError, match=message):
        get_scene(scene).parse_overrides([item])


def test_cli_malformed_set_exits_2_without_traceback():
    _assert_cli_error(_cli("run", "fig3b", "--set", "E_ratio=soft"), r"parameter 'E_ratio': cannot read 'soft' as float")


# ---------------------------------------------------------------------- wrong shapes or dtypes in the API


def test_solve_shell_material_of_wrong_shape(wall):
    load = pressure_load(wall, 0.2)
    T = wall.n_triangles
    with pytest.raises(ParameterError, match=rf"parameter 'E' must be a scalar or have shape \({T},\), got \(7,\)"):
        solve_shell(wall, ShellMaterial(np.full(7, 100.0), 0.2, 0.5), load)
    with pytest.raises(ParameterError, match=rf"parameter 'E' has shape \({T}, 2\): must have shape \(N,\) or a scalar"):
        solve_shell(wall, ShellMaterial(np.full((T, 2), 100.0), 0.2, 0.5), load)
    with pytest.raises(ParameterError, match=r"x0 must be a finite \(\d+, 3\) array"):
        solve_shell(wall, ShellMaterial(), load, x0=np.zeros((3, 3)))


def test_string_where_float_expected(wall, cell):
    from rhjax.rop import RopParams, solve_rop

    with pytest.raises(ParameterError, match=r"parameter 'E' has dtype <U3: must be real numbers in \(0, inf\)"):
        validate_material("abc", 0.2, 0.5)
    with pytest.raises(ParameterError, match=r"parameter 'turgor' = 'x': must be a real number in \(0.101325, 1000\]"):
        pressure_load(wall, "x")
    with pytest.raises(ParameterError, match=r"parameter 'k2' = 'a': must be a real number in \[0, 1e\+06\]"):
        solve_rop(cell, 1.2, RopParams(k2="a"), t_max=1.0)
    with pytest.raises(ParameterError, match=r"parameter 'dt' = 'x': must be a real number in \(0, inf\)"):
        solve_rop(cell, 1.2, RopParams(), dt="x", t_max=1.0)
    with pytest.raises(ParameterError, match=r"parameter 'E_ratio' = '0.7': must be a real number in \[0.001, 1000\]"):
        run_scene("fig3b", {"E_ratio": "0.7"})
    with pytest.raises(ParameterError, match=r"parameter 'n_compartments' = 2.5: must be an integer in \[20, 20000\]"):
        run_scene("fig2b", {"n_compartments": 2.5})


def test_rop_initial_state_of_wrong_shape(cell):
    from rhjax.rop import RopParams, solve_rop

    n = cell.n
    with pytest.raises(ParameterError, match=rf"parameter 'y0\[0\]' has shape \(3,\): must have shape \({n},\)"):
        solve_rop(cell, 1.2, RopParams(), y0=(jnp.ones(3), jnp.ones(3)), t_max=1.0)
    with pytest.raises(ParameterError, match=rf"parameter 'y0': must be a pair \(Ra, Ri\) of \({n},\) arrays"):
        solve_rop(cell, 1.2, RopParams(), y0=(jnp.ones(n),) * 3, t_max=1.0)


def test_check_array_helper_names_shape_dtype_and_range():
    """The helper `solve_rop` (and any entry point) can use for array arguments."""
    with pytest.raises(ParameterError, match=r"parameter 'auxin' has shape \(43,\): must have shape \(40,\) or a scalar"):
        check_array("auxin", np.ones(43), (40,), 0.0, allow_scalar=True)
    with pytest.raises(ParameterError, match=r"parameter 'auxin\[2\]' = nan: must be finite, in \[0, inf\)"):
        check_array("auxin", [1.0, 1.0, NAN], (3,), 0.0)
    with pytest.raises(ParameterError, match=r"parameter 'auxin\[0\]' = -1: must be in \[0, inf\) \(3 entries"):
        check_array("auxin", -np.ones(3), (3,), 0.0)
    with pytest.raises(ParameterError, match=r"parameter 'auxin' has dtype bool: must be real numbers"):
        check_array("auxin", np.ones(3, bool), (3,))
    with pytest.raises(ParameterError, match=r"cannot read list as an array of reals"):
        check_array("auxin", [[1.0], [1.0, 2.0]])
    np.testing.assert_array_equal(check_array("auxin", 2, (40,), 0.0, allow_scalar=True), 2.0)


@pytest.mark.parametrize(
    "auxin, message",
    [
        (np.ones(43), r"parameter 'auxin' has shape \(43,\): must have shape \(40,\)"),
        (np.full(40, NAN), r"parameter 'auxin\[0\]' = nan: must be finite"),
        (np.full(40, -1.0), r"parameter 'auxin\[0\]' = -1: must be in \[0, inf\)"),
        ("one", r"parameter 'auxin' has dtype <U3"),
    ],
)
def test_solve_rop_auxin_of_wrong_shape_or_value(cell, auxin, message):
    from rhjax.rop import RopParams, solve_rop

    with pytest.raises(ParameterError, match=message):
        solve_rop(cell, auxin, RopParams(), t_max=1.0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(y0=(np.full(40, NAN), np.ones(40))), r"parameter 'y0\[0\]\[0\]' = nan: must be finite"),
        (dict(params_r=0.0), r"parameter 'r' = 0: must be in \(0, 1e\+06\]"),
        (dict(seed=-1), r"parameter 'seed' = -1: must be an integer in \[0, inf\)"),
        (dict(noise=NAN), r"parameter 'noise' = nan: must be finite"),
        # noise so large that 1 + noise·ξ < 0 somewhere: a negative start (1e300 used to end in 'dt=nan')
        (dict(noise=1e300), r"parameter 'noise': 1e\+300 makes the initial state negative .* must be < 0\.[0-9]+"),
        (dict(noise=2.0, seed=3), r"parameter 'noise': 2 makes the initial state negative .* of seed 3\)"),
    ],
)
def test_solve_rop_initial_state_values(cell, kwargs, message):
    from rhjax.rop import RopParams, solve_rop

    params = RopParams(r=kwargs.pop("params_r")) if "params_r" in kwargs else RopParams()
    with pytest.raises(ParameterError, match=message):
        solve_rop(cell, 1.2, params, t_max=1.0, **kwargs)


def test_the_largest_noise_the_message_names_is_the_bound(cell):
    """The bound in the message is exact for that seed: just below it the run starts, at it it is refused."""
    import re

    from rhjax.rop import RopParams, initial_state

    with pytest.raises(ParameterError) as info:
        initial_state(cell, 1.2, RopParams(), seed=5, noise=1.0)
    bound = float(re.search(r"must be < ([0-9.e+-]+)", str(info.value)).group(1))
    ra, ri = initial_state(cell, 1.2, RopParams(), seed=5, noise=bound * (1 - 1e-3))
    assert float(min(ra.min(), ri.min())) >= 0.0
    with pytest.raises(ParameterError, match="makes the initial state negative"):
        initial_state(cell, 1.2, RopParams(), seed=5, noise=bound * (1 + 1e-3))


# ---------------------------------------------------------- a time step beyond the RK4 limit (CLI-reachable)


def test_cli_dt_beyond_rk4_limit_exits_2_without_traceback(tmp_path):
    # (the output is checked before the run: it must be writable for the run to start and meet the step check)
    _assert_cli_error(_cli("run", "fig2b", "--no-figure", "--set", "solver=rk4", "--set", "dt=100", "--set", "n_compartments=40",
                           "--set", "aspect=2", "--out", str(tmp_path / "x.h5")),
                      r"RK4 step dt=100 is beyond the stability limit .* so dt must be ≤ [0-9.]+")


def test_dt_beyond_rk4_limit_in_api(cell):
    from rhjax.rop import RopParams, solve_rop

    with pytest.raises(StabilityError, match=r"RK4 step dt=1000 is beyond the stability limit dt·λ_max ≤ 2.785"):
        solve_rop(cell, 1.2, RopParams(), dt=1000.0, t_max=1.0)


# ------------------------------------------------------------------------- read-outs that cannot lie (issue 14)


def test_a_weakly_modulated_field_has_no_peak():
    """Constant auxin 0.5, D2 = 1e-6, k1 = 1000: Ra varies by ~40 % (max/min 1.4); that is no patch."""
    res = run_scene("fig2b", {"t": 0.05, "D2": 1e-6, "k1": 1000.0, "n_compartments": 60, "aspect": 2.0})
    ra = res.groups["rop"]["Ra"]
    assert res.metrics["converged"] == 1.0 and 1.1 < ra.max() / ra.min() < 2.0
    assert res.metrics["rop_peaks"] == 0


def test_nan_in_a_field_is_an_error_not_a_read_out(cell):
    from rhjax.analysis.peaks import find_peaks, rop_metrics

    ra = np.linspace(0.1, 5.0, cell.n)
    ra[7] = NAN
    with pytest.raises(ParameterError, match=r"field 'Ra' holds 1 NaN/Inf values \(first at compartment 7\)"):
        find_peaks(cell, ra)
    with pytest.raises(ParameterError, match=r"field 'auxin' holds 40 NaN/Inf values"):
        rop_metrics(cell, np.linspace(0.1, 5.0, cell.n), None, np.full(cell.n, NAN))


def test_scene_with_a_nan_field_raises_naming_it(monkeypatch):
    import rhjax.scenes.rop as rop_scenes
    from rhjax.errors import ConvergenceError

    real = rop_scenes.rop_fields

    def poisoned(scene, p):
        mesh, auxin, sol = real(scene, p)
        return mesh, np.where(np.arange(mesh.n) == 3, NAN, np.asarray(auxin)), sol

    monkeypatch.setattr(rop_scenes, "rop_fields", poisoned)
    with pytest.raises((ConvergenceError, ParameterError), match=r"'auxin'.* NaN"):
        run_scene("fig2b", {"t_max": 5.0, "n_compartments": 40, "aspect": 2.0})


def test_cli_run_stopped_at_t_max_exits_1_saying_so(tmp_path):
    proc = _cli("run", "fig2a", "--no-figure", "--set", "t_max=10", "--set", "n_compartments=40", "--set", "aspect=2",
                "--out", str(tmp_path / "a.h5"))
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert "rhjax: error: fig2a did not converge: no steady state by t_max = 10 s" in proc.stderr
    assert (tmp_path / "a.h5").exists()


@pytest.mark.parametrize("kwargs, message", [
    (dict(solver="tsit5", rtol=-1.0), r"parameter 'rtol' = -1: must be in \(0, 1\)"),
    (dict(rtol=NAN), r"parameter 'rtol' = nan: must be finite"),
    (dict(atol=-1.0), r"parameter 'atol' = -1: must be in \[0, inf\)"),
    (dict(solver="tsit5", dt=-1.0), r"parameter 'dt' = -1: must be in \(0, inf\)"),
    (dict(solver="kvaerno5", dt=NAN), r"parameter 'dt' = nan: must be finite"),
    (dict(solver="tsit5", max_steps=0), r"parameter 'max_steps' = 0: must be an integer in \[1, inf\)"),
    (dict(max_steps=2.5), r"parameter 'max_steps' = 2.5: must be an integer"),
])
def test_solve_rop_step_options(cell, kwargs, message):
    """Tolerances, first step and step cap of every solver, checked before tracing (a negative rtol returned
    negative concentrations, a NaN dt ran to t_max, max_steps = 0 failed inside diffrax)."""
    from rhjax.rop import solve_rop

    with pytest.raises(ParameterError, match=message):
        solve_rop(cell, 1.2, **kwargs)


def test_one_parameter_set_per_single_solve(cell):
    from rhjax.rop import RopParams, solve_rop
    from rhjax.rop.auxin import AuxinParams, auxin_equilibrium

    with pytest.raises(ParameterError, match=r"'params.k2' has shape \(3,\).*per-compartment.*solve_rop_batch"):
        solve_rop(cell, 1.2, RopParams(k2=jnp.array([0.01, 0.02, 0.03])))
    with pytest.raises(ParameterError, match=r"'D_a' has shape \(2,\).*per-compartment.*vmap"):
        auxin_equilibrium(cell, AuxinParams(D_a=jnp.array([1.0, 2.0])))
    # a per-compartment field is one parameter set: it runs (production only in the basal half here)
    t = jnp.where(jnp.asarray(cell.centroids[:, 0]) < 0.5 * cell.length, 0.02, 0.0)
    A = auxin_equilibrium(cell, AuxinParams(t=t))
    assert A.shape == (cell.n,) and bool(jnp.all(jnp.isfinite(A)))
    constant = auxin_equilibrium(cell, AuxinParams(D_a=0.0, s_in=0.0, s_out=0.0, q=0.1, t=t))  # no transport
    np.testing.assert_allclose(constant, t / 0.1, rtol=1e-14)
    sol = solve_rop(cell, 1.2, RopParams(k2=jnp.full(cell.n, 0.015)), t_max=5.0)
    assert sol.Ra.shape == (cell.n,)


@pytest.mark.parametrize("kwargs, message", [
    (dict(auxin=-5.0), r"parameter 'auxin' = -5: must be in \[0, inf\)"),
    (dict(auxin=NAN), r"parameter 'auxin' = nan: must be finite"),
    (dict(auxin=np.ones((2, 3))), r"parameter 'auxin' has shape \(2, 3\)"),
    (dict(y0=(-np.ones(40), np.ones(40))), r"parameter 'y0\[0\]\[0\]' = -1: must be in \[0, inf\)"),
    (dict(noise=-3.0), r"parameter 'noise' = -3: must be in \[0, inf\)"),
    (dict(rtol=NAN), r"parameter 'rtol' = nan: must be finite"),
    (dict(max_steps=-3), r"parameter 'max_steps' = -3"),
])
def test_solve_rop_batch_checks_what_solve_rop_checks(cell, kwargs, message):
    from rhjax.rop import RopParams, solve_rop_batch

    kwargs = {"auxin": 1.2, **kwargs}
    with pytest.raises(ParameterError, match=message):
        solve_rop_batch(cell, kwargs.pop("auxin"), RopParams(k2=jnp.array([0.015, 0.016])), **kwargs)


@pytest.mark.parametrize("kwargs, message", [
    (dict(max_solves=0), r"parameter 'max_solves' = 0: must be an integer in \[1, inf\)"),
    (dict(P0="x"), r"parameter 'P0' = 'x': must be a real number in \[0.6, 20\]"),
    (dict(P0=-1.0), r"parameter 'P0' = -1: must be in \[0.6, 20\]"),
    (dict(bounds=(20.0, 0.6)), r"parameter 'bounds' = \(20.0, 0.6\): must be ordered, lo < hi"),
    (dict(bounds=(1.0,)), r"parameter 'bounds' = \(1.0,\): must be a pair"),
    (dict(xtol=-1.0), r"parameter 'xtol' = -1: must be in \[0, inf\)"),
    (dict(ftol=NAN), r"parameter 'ftol' = nan: must be finite"),
])
def test_threshold_search_settings_checked_before_any_solve(kwargs, message, monkeypatch):
    from rhjax.threshold import threshold_pressure
    from rhjax.wall import WallModel, wall_model

    model = wall_model(h=4.0)
    from rhjax.threshold import _check_search

    assert _check_search("P0", 2.0, np.array([0.6, 20.0]), 1e-9, 1e-11, 30)[1] == (0.6, 20.0)  # an array pair is a pair
    monkeypatch.setattr(WallModel, "alignment_and_grad", lambda *a, **k: pytest.fail("solved before checking"))
    with pytest.raises(ParameterError, match=message):
        threshold_pressure(0.7, model=model, **kwargs)


def test_scan_options_checked_and_failed_points_reported(tmp_path):
    import warnings

    from rhjax.scan import run_scan

    def point(p):
        return {"y": jnp.where(p["x"] > 1.5, jnp.nan, 2 * p["x"])}

    axes = {"x": np.array([1.0, 2.0])}
    for kw, message in [(dict(batch_size=0), r"'batch_size' = 0: must be an integer in \[1, inf\)"),
                        (dict(batch_size=NAN), r"'batch_size' = nan"), (dict(retries=-1), r"'retries' = -1")]:
        with pytest.raises(ParameterError, match=message):
            run_scan("t", point, axes, tmp_path / "a.h5", progress=False, **kw)
    with pytest.raises(ParameterError, match=r"scan axis 'x' = \['a', 'b'\]: must be a non-empty 1-D array"):
        run_scan("t", point, {"x": ["a", "b"]}, tmp_path / "b.h5", progress=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        grid = run_scan("t", point, axes, tmp_path / "c.h5", progress=False)
    assert grid["done"].all() and np.isnan(grid["y"][1]) and grid["y"][0] == 2.0
    assert any("1 of 2 points have non-finite outputs" in str(w.message) and "'x': 2.0" in str(w.message)
               for w in caught), [str(w.message) for w in caught]


def test_mesh_and_material_inputs():
    from rhjax.errors import ResourceError
    from rhjax.mesh.cell import cell_mesh
    from rhjax.mesh.wall import rect_wall_mesh

    with pytest.raises(ResourceError, match=r"patch_mesh\(h=0.0001\): a wall solve on about .* dofs .*use a larger h"):
        patch_mesh(h=1e-4)  # refused before meshing (it would make ~1e11 triangles first)
    with pytest.raises(ResourceError, match=r"rect_wall_mesh\(h=0.001\)"):
        rect_wall_mesh(h=1e-3)
    for width in (1e308, 1e-300):
        with pytest.raises(ParameterError, match=r"parameter 'width' = .*: must be in \[1e-06, 1e\+06\]"):
            cell_mesh(width=width)
    with pytest.raises(ParameterError, match=r"parameter 'E' = 'abc': must be a real number"):
        ShellMaterial(E="abc")


def test_cli_option_named_as_typed():
    proc = _cli("threshold", "--e-ratio", "0.7", "--p0", "nan")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "parameter '--p0' = nan: must be finite" in proc.stderr, proc.stderr


@pytest.mark.parametrize("value", [np.zeros(0), np.array(["rk4", "rk4"]), ["rk4"], 3, None])
def test_a_choice_that_is_not_a_name_is_a_named_error(value):
    """Found by the property tests: an empty array as a scene's `auxin_method` raised numpy's "truth value of an
    empty array is ambiguous" from `value not in choices` instead of a ParameterError naming the parameter."""
    from rhjax.errors import check_choice

    with pytest.raises(ParameterError, match=r"parameter 'solver' = .*: must be one of \['rk4', 'rodas4'\]"):
        check_choice("solver", value, ("rk4", "rodas4"))
    assert check_choice("solver", "rk4", ("rk4", "rodas4")) == "rk4"
    with pytest.raises(ParameterError, match="parameter 'auxin_method'"):
        get_scene("fig2a").resolve({"auxin_method": np.zeros(0)})


def test_solve_rop_batch_names_a_parameter_of_too_many_axes(cell):
    from rhjax.rop import RopParams, solve_rop_batch

    with pytest.raises(ParameterError, match=r"parameter 'params.k2' has shape \(2, 40\): solve_rop_batch takes "
                                             r"one value per member"):
        solve_rop_batch(cell, 1.2, RopParams(k2=np.full((2, cell.n), 0.015)))


@pytest.mark.parametrize("flag", ["polish", "throw"])
def test_solve_rop_flags_must_be_bools(cell, flag):
    from rhjax.rop import solve_rop

    with pytest.raises(ParameterError, match=rf"parameter '{flag}' = 'no': must be True or False"):
        solve_rop(cell, 1.2, **{flag: "no"})


@pytest.mark.parametrize("name, args, message", [
    ("find_peaks", lambda m: (np.zeros(0),), r"field 'Ra' has shape \(0,\): must have shape \(40,\)"),
    ("find_peaks", lambda m: ("abc",), r"field 'Ra': cannot read str as an array of reals"),
    # an all-NaN field gave 7 "peaks" of NaN prominence
    ("peak_prominences", lambda m: (np.full(m.n, np.nan),), r"field 'field' holds 40 NaN/Inf values"),
    ("rop_metrics", lambda m: (np.ones(m.n), np.ones(m.n), np.ones(3)), r"field 'auxin' has shape \(3,\)"),
])
def test_the_read_outs_name_a_field_they_cannot_read(cell, name, args, message):
    """(found by probing: numpy's own ValueError, or NaN peaks)"""
    import rhjax.analysis.peaks as peaks

    with pytest.raises(ParameterError, match=message):
        getattr(peaks, name)(cell, *args(cell))


@pytest.mark.parametrize("value", [[[], [0.0]], [[1.0], [2.0, 3.0]], object()])
def test_a_parameter_numpy_cannot_read_is_named(value):
    """A ragged list for a rate (found by the property test) ended in numpy's 'inhomogeneous shape' ValueError."""
    from rhjax import AuxinParams, RopParams
    from rhjax.spec import check_params

    for params in (AuxinParams(D_a=value), RopParams(k2=value)):
        with pytest.raises(ParameterError, match=r"parameter '(D_a|k2)' = .*: must be a real number in \[0, 1e\+06\]"):
            check_params(params)
