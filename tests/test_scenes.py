"""Scene parameters are checked (name, type, range) before anything runs."""

import pytest

from rhjax.errors import ParameterError
from rhjax.scenes.registry import SCENES, get_scene


def test_every_scene_resolves_with_valid_defaults():
    for scene in SCENES.values():
        params = scene.resolve()
        assert set(params) == set(scene.specs())
        scene.resolve(quick=True)


def test_scene_solver_choices_are_the_rop_solvers():
    from rhjax.rop.solve import SOLVERS
    from rhjax.scenes.registry import ROP_SETTINGS, ROP_SOLVERS

    assert ROP_SOLVERS == SOLVERS and ROP_SETTINGS["solver"].default in SOLVERS


def test_constant_auxin_scenes_have_the_papers_levels():
    for name, level in [("fig2b", 1.1), ("fig2c", 1.2), ("fig2d", 1.3)]:
        p = get_scene(name).resolve()
        assert p["t"] / p["q"] == pytest.approx(level)
        assert "auxin_transport" not in get_scene(name).effects


def test_unknown_scene_lists_known_ones():
    with pytest.raises(ParameterError, match="unknown scene 'nope'; known scenes: .*fig2a"):
        get_scene("nope")


def test_unknown_parameter_lists_valid_names():
    with pytest.raises(ParameterError, match=r"unknown parameter 'k3'.*valid names: .*k2"):
        get_scene("fig2a").parse_overrides(["k3=1"])


@pytest.mark.parametrize(
    "item, message",
    [
        ("k2", r"--set expects NAME=VALUE"),
        ("k2=abc", r"parameter 'k2': cannot read 'abc' as float"),
        ("k2=-1", r"parameter 'k2' = -1: must be in \[0, 1e\+06\]"),
        ("r=0", r"parameter 'r' = 0: must be in \(0, 1e\+06\]"),
        ("k2=nan", r"parameter 'k2' = nan: must be finite"),
        ("n_compartments=2.5", r"parameter 'n_compartments': cannot read '2.5' as int"),
        ("n_compartments=5", r"parameter 'n_compartments' = 5: must be an integer in \[20, 20000\]"),
        ("solver=euler", r"parameter 'solver' = 'euler': must be one of \['dopri5'"),
    ],
)
def test_malformed_overrides_name_parameter_and_range(item, message):
    with pytest.raises(ParameterError, match=message):
        get_scene("fig2a").parse_overrides([item])


def test_constant_auxin_needs_degradation():
    """q = 0 is allowed where auxin is transported to a sink; with constant auxin A = t/q it is refused."""
    from rhjax.scenes.run import run_scene

    with pytest.raises(ParameterError, match=r"parameter 'q' = 0: scene 'fig2c' has constant auxin A = t/q"):
        run_scene("fig2c", {"q": 0.0})


def test_a_figure_title_names_the_values_a_run_changed():
    """The summary carries the scene's numbers ('softened patch (70 MPa)'): a run with another E ratio says so
    on its figure; the scene's own and quick values add nothing."""
    scene = get_scene("fig3b")
    assert scene.title() == scene.title(scene.resolve({}, quick=True)) == f"fig3b: {scene.summary}"
    assert scene.title(scene.resolve({"E_ratio": 0.5, "h": 3.0}, quick=True)) == (
        f"fig3b: {scene.summary}\nrun with E_ratio = 0.5, h = 3")
