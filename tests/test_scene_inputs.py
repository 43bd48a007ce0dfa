"""A scene refuses a parameter value it would not run: an input it ignores must not be recorded as run."""

import subprocess
import sys

import pytest

from rhjax.errors import ParameterError
from rhjax.rop.auxin import AuxinParams
from rhjax.scenes.registry import SCENES, get_scene
from rhjax.spec import specs

CONSTANT_AUXIN_SCENES = [n for n, s in SCENES.items() if s.kind == "rop" and "auxin_transport" not in s.effects]

# Eq 1's fields a constant-auxin scene does not read (it reads A = t/q), each at a valid value other than the scene's
UNUSED = [(k, 0.5) for k in specs(AuxinParams) if k not in ("t", "q")] + [("auxin_method", "time")]


def test_the_constant_auxin_scenes_are_the_papers():
    assert CONSTANT_AUXIN_SCENES == ["fig2b", "fig2c", "fig2d"]
    assert [k for k, _ in UNUSED] == ["D_a", "s_in", "s_out", "auxin_method"]


@pytest.mark.parametrize("scene", CONSTANT_AUXIN_SCENES)
@pytest.mark.parametrize("name, value", UNUSED)
def test_a_constant_auxin_scene_refuses_auxin_transport_overrides(scene, name, value):
    """Found by probing: `fig2c --set s_in=0.5 --set D_a=5` ran the constant t/q and wrote s_in = 0.5, D_a = 5
    into the file's params."""
    own = get_scene(scene).resolve()[name]
    shown = repr(own) if isinstance(own, str) else f"{own:g}"
    with pytest.raises(ParameterError, match=rf"^parameter '{name}' = .*: scene '{scene}' has no auxin_transport "
                                             rf"effect \(auxin is the constant t/q\), so it must be {shown}; "
                                             r"scenes with it: fig2a$"):
        get_scene(scene).resolve({name: value})
    with pytest.raises(ParameterError, match=f"parameter '{name}'"):  # with --quick too
        get_scene(scene).resolve({name: value}, quick=True)


@pytest.mark.parametrize("name, value", UNUSED)
def test_the_scene_value_of_an_unused_parameter_is_accepted_as_an_override(name, value):
    scene = get_scene("fig2c")
    own = scene.resolve()[name]
    assert scene.resolve({name: own})[name] == own
    assert get_scene("fig2a").resolve({name: value})[name] == value  # the gradient scene reads every one


def test_a_constant_auxin_scene_takes_its_level_t_and_q():
    p = get_scene("fig2c").resolve({"t": 0.26, "q": 0.2})
    assert p["t"] / p["q"] == pytest.approx(1.3)


@pytest.mark.parametrize("scene, name, value, effect, neutral", [
    ("fig3c", "P_ratio", 2.0, "patch_pressure", "1"),
    ("uniform", "E_ratio", 0.5, "patch_material", "1"),
    ("fig4a", "E_ratio", 1.3, "patch_material", "1"),
])
def test_a_wall_scene_refuses_a_patch_ratio_it_lacks_the_effect_of(scene, name, value, effect, neutral):
    """The wall scenes' check, now the one mechanism of every kind, and at resolve: before the cost estimate."""
    with pytest.raises(ParameterError, match=rf"parameter '{name}' = {value:g}: scene '{scene}' has no {effect} "
                                             rf"effect \(.*\), so it must be {neutral}; scenes with it: fig"):
        get_scene(scene).resolve({name: value})


def test_the_command_line_refuses_an_ignored_auxin_parameter_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "rhjax.cli", "run", "fig2c", "--set", "n_compartments=60",
                           "--set", "s_in=0.5", "--set", "D_a=5", "--out", "c1.h5"],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "rhjax: error: parameter 'D_a' = 5: scene 'fig2c' has no auxin_transport effect (auxin is the constant "
        "t/q), so it must be 0; scenes with it: fig2a"]
    assert list(tmp_path.iterdir()) == []  # refused before any work


def test_the_scenes_edge_limit_is_the_wall_meshes():
    """`rhjax.spec.MAX_EDGE_SHARE` is the wall meshes' rule (h at most a quarter of the smallest side), read by the
    meshes and by the scenes and the command line, which check `h` by one range before any mesh."""
    from rhjax.mesh.wall import patch_mesh, rect_wall_mesh
    from rhjax.scenes.registry import wall_h_spec
    from rhjax.spec import MAX_EDGE_SHARE

    assert wall_h_spec(20.0).hi == MAX_EDGE_SHARE * 20.0 == 5.0 and wall_h_spec(1000.0).hi == 10.0
    assert patch_mesh(20.0, 2.5, h=5.0).n_triangles > 0 and rect_wall_mesh(80.0, 20.0, h=5.0).n_triangles > 0
    for make in (lambda: patch_mesh(20.0, 2.5, h=5.0001), lambda: rect_wall_mesh(80.0, 20.0, h=5.0001)):
        with pytest.raises(ParameterError, match=r"parameter 'h' = 5.0001: must be in \(0, 5\]"):
            make()


@pytest.mark.parametrize("overrides, quick, message", [
    ({"h": 0.0}, False, r"parameter 'h' = 0: must be in \[0.05, 5\]"),
    ({"h": 7.0}, True, r"parameter 'h' = 7: must be in \[0.05, 5\]"),
    ({"h": 7.0, "size": 10.0}, False, r"parameter 'h' = 7: must be in \[0.05, 2.5\]"),
    ({"h": 12.0, "size": 100.0}, False, r"parameter 'h' = 12: must be in \[0.05, 10\]"),
])
def test_a_wall_scene_checks_its_mesh_edge_by_one_range(overrides, quick, message):
    with pytest.raises(ParameterError, match="^" + message + "$"):
        get_scene("fig3c").resolve(overrides, quick=quick)
    assert get_scene("fig3a").resolve({"h": 5.0})["h"] == 5.0  # the rectangle's smallest side, 20 µm
    with pytest.raises(ParameterError, match=r"parameter 'h' = 5.5: must be in \[0.05, 5\]"):
        get_scene("fig3a").resolve({"h": 5.5})
