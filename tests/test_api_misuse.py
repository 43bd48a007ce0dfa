"""Issue 14, items 5 and 6: misuse of the Python API gets a named rhjax error naming the function, the argument,
what was expected and what came; an entry point called with JAX's x64 mode off refuses, naming float64.

Every check runs before anything is built or traced (`rhjax.errors.check_call`), so these tests compile nothing.
"""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

import rhjax
from rhjax.errors import ParameterError


@pytest.fixture(scope="module")
def cell():
    return rhjax.cell_mesh(20, aspect=1.0)


@pytest.fixture(scope="module")
def wall():
    return rhjax.patch_mesh(h=4.0)


CASES = {
    "solve_rop params dict": (lambda c, w: rhjax.solve_rop(c, 1.0, {"k2": 0.02}),
                              r"solve_rop: parameter 'params' must be a RopParams, got dict: write RopParams\(k2=0.02\)"),
    "solve_rop wall mesh": (lambda c, w: rhjax.solve_rop(w, 1.0),
                            r"solve_rop: parameter 'mesh' must be a CellMesh \(made by rhjax.cell_mesh\(...\)\), "
                            "got TriMesh"),
    "auxin_equilibrium list": (lambda c, w: rhjax.auxin_equilibrium([1.0, 2.0, 3.0]),
                               r"auxin_equilibrium: parameter 'mesh' must be a CellMesh .*got list"),
    "auxin_equilibrium params dict": (lambda c, w: rhjax.auxin_equilibrium(c, {"D_a": 1.0}),
                                      r"parameter 'params' must be an AuxinParams, got dict: write AuxinParams\(D_a=1.0\)"),
    "pressure_load cell mesh": (lambda c, w: rhjax.pressure_load(c),
                                r"pressure_load: parameter 'mesh' must be a TriMesh \(made by rhjax.patch_mesh"),
    "solve_shell material dict": (lambda c, w: rhjax.solve_shell(w, {"E": 100.0}, rhjax.pressure_load(w)),
                                  r"solve_shell: parameter 'material' must be a ShellMaterial, got dict"),
    "solve_shell load None": (lambda c, w: rhjax.solve_shell(w, rhjax.ShellMaterial(), None),
                              r"solve_shell: parameter 'load' must be a PressureLoad \(made by rhjax.pressure_load"),
    "solve_shell cell mesh": (lambda c, w: rhjax.solve_shell(c, rhjax.ShellMaterial(), None),
                              r"solve_shell: parameter 'mesh' must be a TriMesh"),
    "threshold_pressure model None": (lambda c, w: rhjax.threshold_pressure(0.7, model=None),
                                      r"threshold_pressure: parameter 'model' must be a WallModel \(made by "
                                      r"rhjax.wall_model\(...\)\), got NoneType"),
    "threshold_curve model str": (lambda c, w: rhjax.threshold_curve([0.7], model="wall"),
                                  r"threshold_curve: parameter 'model' must be a WallModel"),
    "run_scene name int": (lambda c, w: rhjax.run_scene(3), r"run_scene: parameter 'name' must be a str, got int"),
    "run_scene overrides list": (lambda c, w: rhjax.run_scene("fig2a", ["k2=1"]),
                                 r"run_scene: parameter 'overrides' must be a Mapping or None, got list"),
    "run_scan axes list": (lambda c, w: rhjax.run_scan("s", lambda p: p, [1.0], "s.h5"),
                           r"run_scan: parameter 'axes' must be a Mapping, got list"),
    "run_scan point_fn int": (lambda c, w: rhjax.run_scan("s", 3, {"a": [1.0]}, "s.h5"),
                              r"run_scan: parameter 'point_fn' must be a function"),
    "run_scan out int": (lambda c, w: rhjax.run_scan("s", lambda p: p, {"a": [1.0]}, 5),
                         r"run_scan: parameter 'out' must be a str or PathLike, got int"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_wrong_argument_types_name_the_function_argument_and_expected_type(case, cell, wall, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing may be written, but if it were, not into the repository
    call, message = CASES[case]
    with pytest.raises(ParameterError, match=message):
        call(cell, wall)
    assert list(tmp_path.iterdir()) == []


def test_a_threshold_theta_of_the_wrong_type_is_named():
    model = rhjax.wall_model(h=4.0)
    with pytest.raises(ParameterError, match=r"threshold_pressure: parameter 'theta' must be a WallParams or None, "
                                             r"got dict: write WallParams\(E=100.0\)"):
        rhjax.threshold_pressure(0.7, model=model, theta={"E": 100.0})


def test_x64_off_after_import_is_refused_naming_float64():
    """With x64 switched off after `import rhjax`, every computing entry point refuses (JAX would otherwise
    run in float32, below the solvers' tolerances); the CPU-only mesh builders keep working (numpy float64)."""
    script = textwrap.dedent("""
        import jax, rhjax
        cell = rhjax.cell_mesh(20, aspect=1.0)
        wall = rhjax.patch_mesh(h=4.0)
        jax.config.update("jax_enable_x64", False)
        calls = {"solve_rop": lambda: rhjax.solve_rop(cell, 1.0),
                 "auxin_equilibrium": lambda: rhjax.auxin_equilibrium(cell),
                 "wall_model": lambda: rhjax.wall_model(h=4.0),
                 "coupled_model": lambda: rhjax.coupled_model(),
                 "pressure_load": lambda: rhjax.pressure_load(wall),
                 "run_scene": lambda: rhjax.run_scene("fig2a"),
                 "run_scan": lambda: rhjax.run_scan("s", lambda p: p, {"a": [1.0]}, "never.h5")}
        for name, call in calls.items():
            try:
                call()
                print(name, "ran")
            except rhjax.PrecisionError as exc:
                print(name, "refused:", exc)
        print("mesh", rhjax.cell_mesh(24, aspect=1.0).n)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 8, proc.stdout
    for line in lines[:-1]:
        name = line.split()[0]
        assert line.startswith(f"{name} refused: {name}: rhjax needs float64, but JAX's x64 mode is off"), line
        assert "jax.config.update('jax_enable_x64', True)" in line
    assert lines[-1] == "mesh 24"


def test_jax_enable_x64_0_in_the_environment_is_overridden_by_import_rhjax():
    script = "import rhjax; print(rhjax.RopParams().k2.dtype, rhjax.auxin_equilibrium(rhjax.cell_mesh(20, aspect=1.0)).dtype)"
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                          env={**__import__("os").environ, "JAX_ENABLE_X64": "0"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == ["float64", "float64"]


@pytest.mark.parametrize("call, message", [
    (lambda: rhjax.cell_mesh([20]), r"cell_mesh: parameter 'n_compartments' = \[20\]: must be a number or a string, "
                                    "not list"),
    (lambda: rhjax.patch_mesh(h=[1.0]), r"patch_mesh: parameter 'h' = \[1.0\]: must be a number"),
    (lambda: rhjax.wall_model(h=[1.0]), r"wall_model: parameter 'h' = \[1.0\]: must be a number"),
])
def test_cached_factories_name_an_unhashable_argument(call, message):
    with pytest.raises(ParameterError, match=message):
        call()


def test_auxin_without_a_unique_equilibrium_is_refused(cell):
    """Found by tests/test_properties.py: q = D_a = 0 (singular), and q ≈ 0 without a sink (LU garbage)."""
    with pytest.raises(ParameterError, match=r"no unique equilibrium: q = 0 and D_a = 0"):
        rhjax.auxin_equilibrium(cell, rhjax.AuxinParams(D_a=0.0, s_in=0.0, s_out=1.0, q=0.0))
    with pytest.raises(rhjax.ConvergenceError, match=r"auxin_equilibrium: \d+ of 24 values of 'A' are "
                                                     r"(negative|NaN or Inf).*singular or too ill-conditioned"):
        rhjax.auxin_equilibrium(rhjax.cell_mesh(24, aspect=1.5),
                                rhjax.AuxinParams(D_a=3.0, s_in=1.0, s_out=0.0, q=1.1754943508222875e-38))


# ------------------------------------------------- the wall's host helpers (found by probing the API, 2026-12-25)

@pytest.fixture(scope="module")
def model():
    return rhjax.wall_model(h=5.0)  # the mesh and its system only: every case below is refused before a solve


WALL_CASES = {
    "u0 of the wrong length": (lambda m, W, T: m.solve(m.params(), np.zeros(5)),
                               r"parameter 'u0' has shape \(5,\): must have shape \(\d+,\)"),
    "u0 of the wrong rank": (lambda m, W, T: m.alignment_value(m.params(), np.zeros((m.system.n_free, 1))),
                             r"parameter 'u0' has shape \(\d+, 1\)"),
    "u0 not finite": (lambda m, W, T: m.solve(m.params(), np.full(m.system.n_free, np.nan)),
                      r"parameter 'u0\[0\]' = nan: must be finite"),
    "theta a dict": (lambda m, W, T: m.solve({"E": 1}), r"parameter 'theta' must be a WallParams, got dict"),
    "theta None": (lambda m, W, T: m.alignment_and_grad(None), r"parameter 'theta' must be a WallParams, got NoneType"),
    "several E ratios": (lambda m, W, T: m.params(E_ratio=[0.7, 0.8]),
                         r"parameter 'E_ratio' has shape \(2,\): a WallParams holds one value of each"),
    "an unknown name": (lambda m, W, T: m.params(foo=1),
                        r"unknown wall parameter 'foo': the parameters are E_ratio, P_ratio, E, turgor"),
    "a string E ratio": (lambda m, W, T: m.params(E_ratio="0.7"), r"parameter 'E_ratio' = '0.7': must be a real"),
    "a bool E ratio": (lambda m, W, T: m.params(E_ratio=True), r"parameter 'E_ratio' = True: must be a real"),
    "fields not a pair": (lambda m, W, T: W.alignment_field_gradients(m, m.params(), fields=np.zeros(T)),
                          r"parameter 'fields': must be a pair \(dE, dp\)"),
    "fields of the wrong length": (lambda m, W, T: W.alignment_field_gradients(m, m.params(),
                                                                               fields=(np.zeros(3), np.zeros(3))),
                                   r"parameter 'fields\[0\]' has shape \(3,\)"),
    "fields making E negative": (lambda m, W, T: m.alignment_field_gradients(m.params(),
                                                                             fields=(np.full(T, -200.0), np.zeros(T))),
                                 r"the modulus E \+ dE must be > 0 MPa in every triangle; triangle \d+ has -100"),
    "fields making a suction": (lambda m, W, T: W.alignment_field_gradients(m, m.params(),
                                                                            fields=(np.zeros(T), np.full(T, -1.0))),
                                r"the load p \+ dp must be > 0 MPa"),
    "fields not finite": (lambda m, W, T: W.alignment_field_gradients(m, m.params(),
                                                                      fields=(np.full(T, np.nan), np.zeros(T))),
                          r"parameter 'fields\[0\]\[0\]' = nan: must be finite"),
    "threshold_stiffness without a model": (lambda m, W, T: rhjax.threshold.threshold_stiffness(model=None),
                                            r"threshold_stiffness: parameter 'model' must be a WallModel"),
    "bisection without a model": (lambda m, W, T: rhjax.threshold.bisection(0.7, model=None),
                                  r"bisection: parameter 'model' must be a WallModel"),
    "threshold_curve of text": (lambda m, W, T: rhjax.threshold.threshold_curve("abc", model=m),
                                r"parameter 'E_ratios' = 'abc': must be a non-empty 1-D sequence of reals"),
    "threshold u0 of the wrong length": (lambda m, W, T: rhjax.threshold.threshold_pressure(0.7, model=m, u0=np.zeros(3)),
                                         r"parameter 'u0' has shape \(3,\)"),
}


@pytest.mark.parametrize("case", list(WALL_CASES))
def test_wall_helpers_refuse_bad_arguments_by_name(case, model):
    import rhjax.threshold  # noqa: F401
    import rhjax.wall as W

    call, message = WALL_CASES[case]
    with pytest.raises(ParameterError, match=message):
        call(model, W, model.system.n_triangles)


@pytest.mark.parametrize("call, message", [
    # the factories' cache takes True for 1: wall_model(h=True) returned the h = 1 model made earlier
    (lambda: rhjax.wall_model(h=True), r"wall_model: parameter 'h' = True: must be a number"),
    (lambda: rhjax.wall_model(h=5.0, atmospheric_offset="no"),
     r"wall_model: parameter 'atmospheric_offset' = 'no': must be True or False"),
    (lambda: rhjax.cell_mesh(n_compartments=True), r"cell_mesh: parameter 'n_compartments' = True: must be a number"),
])
def test_a_cached_factory_refuses_a_bool_for_a_number_and_a_word_for_a_bool(call, message):
    with pytest.raises(ParameterError, match=message):
        call()


# ------------------------------------------------- third probing round (2026-12-25): meshes and the molecular API

def test_the_molecular_api_checks_what_the_arrays_path_checks(cell):
    """Found by probing: source_rows = 1e8 looped for minutes; a callable auxin of complex or bool values was
    cast (the imaginary part dropped, bools read as 0/1) where the same array is refused; the documented bool
    mask of one side of the outline was refused by solve_rop; a boundary of the wrong length, seeds = 5 and a
    non-mesh for outline_sides ended in raw errors."""
    import time

    from rhjax.errors import MeshError
    from rhjax.mesh.cell import outline_sides
    from rhjax.rop import RopParams, rop_system, solve_rop_batch

    tic = time.perf_counter()
    with pytest.raises(ParameterError, match=r"parameter 'source_rows' = 100000000: must be an integer in \[1, 30\]"):
        rhjax.cell_mesh(30, aspect=2.0, source_rows=10**8)
    assert time.perf_counter() - tic < 5
    with pytest.raises(MeshError, match="source and sink sets must be non-empty and disjoint"):
        rhjax.cell_mesh(20, aspect=1.0, source_rows=20)  # in range: its rings reach the sink, and it says so
    for bad, dtype in ((lambda x, y: np.ones_like(x) + 1j, "complex128"), (lambda x, y: x > 0.5, "bool"),
                       (lambda x, y: "abc", "<U3")):
        with pytest.raises(ParameterError, match=rf"parameter 'auxin' has dtype {dtype}: must be real numbers"):
            rhjax.solve_rop(cell, bad)
    lower = outline_sides(cell)["lower"]
    with pytest.raises(ParameterError, match=r"parameter 'boundary' has shape \(3,\): must have shape \(20,\)"):
        rop_system(cell, 1.2, RopParams(), boundary=np.ones(3))
    with pytest.raises(ParameterError, match=r"parameter 'seeds' = 5: must be a sequence of seeds"):
        solve_rop_batch(cell, 1.2, RopParams(k2=np.array([0.015, 0.016])), seeds=5)
    with pytest.raises(ParameterError, match=r"outline_sides: parameter 'mesh' must be a CellMesh .*, got str"):
        outline_sides("x")
    a = rhjax.solve_rop(cell, 1.2, boundary=lower, solver="rodas4")
    b = rhjax.solve_rop(cell, 1.2, boundary=lower.astype(float), solver="rodas4")
    assert a.converged and np.array_equal(np.asarray(a.Ra), np.asarray(b.Ra))
    full = rhjax.solve_rop(cell, 1.2, solver="rodas4")  # the loss on one side only is another equilibrium
    assert not np.allclose(np.asarray(a.Ra), np.asarray(full.Ra))


def test_a_hand_built_wall_gets_the_generators_checks_and_a_patch_modulus_needs_a_patch():
    """Found by probing: a wall with no node clamped ran a whole load continuation (8.7 s) before a
    ConvergenceError; with_patch on a mesh without a patch dropped E_patch without a word."""
    import dataclasses

    from rhjax.errors import MeshError
    from rhjax.mesh.wall import rect_wall_mesh
    from rhjax.shell import ShellMaterial, pressure_load, solve_shell

    rect = rect_wall_mesh(20.0, 10.0, h=2.5)
    free = dataclasses.replace(rect, fixed=np.zeros_like(rect.fixed))
    with pytest.raises(MeshError, match="every outline node must be clamped"):
        solve_shell(free, ShellMaterial(100.0, 0.2, 0.5), pressure_load(free, 0.2))
    with pytest.raises(ParameterError, match=r"a patch modulus needs a mesh with a patch"):
        ShellMaterial.with_patch(rect, 100.0, 70.0)
    assert float(ShellMaterial.with_patch(rect, 100.0, 100.0).E) == 100.0  # equal moduli are a uniform wall
