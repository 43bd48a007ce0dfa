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
    """A run with other values than the scene's says so on its figure; the scene's own and quick values add
    nothing. Without a run, the title is the scene's summary (the paper's expectation)."""
    scene = get_scene("fig3b")
    assert scene.title() == f"fig3b: {scene.summary}"
    assert scene.title(scene.resolve({}, quick=True)) == "Fig 3B (fig3b): softened patch (70 MPa)"
    assert scene.title(scene.resolve({"E_ratio": 0.5, "h": 3.0}, quick=True)) == (
        "Fig 3B (fig3b): softened patch (50 MPa)\nrun with E_ratio = 0.5, h = 3")


_WALL = {"radial_alignment": -0.150, "radial_alignment_uniform": 0.033, "valid": 1.0}


@pytest.mark.parametrize("scene, overrides, metrics, says, never", [
    # found by probing: titled "stiffened patch (130 MPa): radial stress around it" over an alignment of -0.150
    ("fig3c", {"E_ratio": 0.5}, _WALL,
     ["Fig 3C (fig3c): softened patch (50 MPa)", "-> circumferential stress around it (alignment -0.150, "
      "uniform wall +0.033)", "run with E_ratio = 0.5"], ["stiffened", "radial stress", "130"]),
    ("fig3c", {}, {**_WALL, "radial_alignment": 0.2}, ["stiffened patch (130 MPa)", "-> radial stress around it"],
     ["circumferential"]),
    ("fig4a", {"P_ratio": 3.0}, {**_WALL, "radial_alignment": 0.1},
     ["Fig 4A (fig4a): extra pressure in the patch (0.6 vs 0.2 MPa)", "-> radial stress"], ["0.4 vs"]),
    ("fig4b", {"P_ratio": 1.0}, _WALL, ["softened patch (70 MPa) with no extra pressure in the patch",
                                        "-> circumferential"], ["extra pressure in the patch ("]),
    ("fig3b", {}, {**_WALL, "valid": 0.0}, ["outside the wall model's valid range"], []),
    ("fig3d", {"E_ratio": 0.8}, {"w_center_soft": 1.0, "w_center_stiff": 1.2, "w_center_uniform": 1.1},
     ["across a 80 MPa and a 120 MPa patch", "the 80 MPa patch flattens, the 120 MPa patch bulges"], ["70"]),
    ("fig4d", {"E_ratio": 1.3}, {"alignment_at_max_ratio_patch": 0.4, "P_ratio_crossing_patch": float("nan")},
     ["stiffened patch (130 MPa)", "the patch stays radial up to ratio 2.5"], ["softened"]),
    # found by probing: a peak on the cell's side (lateral 0.08) was titled "one basal, central ROP patch"
    ("fig2a", {}, {"rop_peaks": 1.0, "rop_peak_axial": 0.23, "rop_peak_lateral": 0.08, "auxin_gradient": 0.2},
     ["Fig 2A (fig2a): auxin gradient 20% (basal source, apical sink)",
      "-> one ROP peak, basal, at the cell's side (0.23 along, 0.08 across)"], ["central"]),
    ("fig2c", {"t": 0.13}, {"rop_peaks": 3.0, "rop_peak_axial": 0.8, "rop_peak_lateral": 0.5, "converged": 0.0},
     ["Fig 2C (fig2c): constant auxin 1.3", "-> 3 ROP peaks, the highest apical, central (0.80 along, 0.50 "
      "across), not at steady state"], ["1.2", "one peak"]),
    ("fig2b", {}, {"rop_peaks": 0.0, "rop_peak_axial": float("nan"), "rop_peak_lateral": float("nan")},
     ["-> no ROP peak"], []),
    ("coupled-soft", {"E_ratio": 1.3}, {**_WALL, "rop_peaks": 1.0, "rop_peak_axial": 0.2, "rop_peak_lateral": 0.5},
     ["coupled-soft: auxin -> ROP patch -> stiffened wall (130 MPa) where ROP is active",
      "circumferential stress around the patch"], ["softened"]),
])
def test_a_title_says_what_ran_and_what_it_measured(scene, overrides, metrics, says, never):
    """The title is made from the run's parameters and metrics, never from the paper's expectation (the summary),
    and keeps the paper's panel."""
    s = get_scene(scene)
    title = s.title(s.resolve(overrides), metrics)
    for text in says:
        assert text in title, title
    for text in never:
        assert text not in title, title


def test_every_paper_scene_names_its_panel():
    from rhjax.reproduce import PAPER_FIGURES

    for fig, names in PAPER_FIGURES.items():
        for name, letter in zip(names, "ABCDE"):
            assert get_scene(name).panel == f"Fig {fig[3]}{letter}"
    assert get_scene("uniform").panel == get_scene("coupled-soft").panel == ""


def _wall_figure(tmp_path, mesh, monkeypatch=None):
    """`plot_wall` of a synthetic stress field on `mesh` (no solve): σ1 rises with the distance from the centre."""
    import numpy as np

    from rhjax.plot import plot_wall

    r = np.hypot(*mesh.centroids.T)
    shell = {"sigma_principal": np.column_stack([r, 0.5 * r]),
             "sigma_directions": np.tile(np.array([[1.0, 0, 0], [0, 1.0, 0]]), (len(r), 1, 1))}
    scene = get_scene("fig3c" if mesh.patch_radius is not None else "fig3a")
    metrics = {"radial_alignment": 0.1, "radial_alignment_uniform": 0.0, "transverse_fraction": 0.9}
    return plot_wall(mesh, shell, tmp_path / "w.png", scene=scene, params=scene.resolve(quick=True),
                     metrics=metrics, groups={}), r


def test_a_wall_figure_draws_both_panels_on_one_colour_range(tmp_path, monkeypatch):
    """Found by probing: the whole wall (0-3.6 MPa) and its close-up (0.8-3.6 MPa) had each their own colour
    range, so one colour stood for two stresses. Both are the range of the whole field now."""
    import rhjax.plot
    from rhjax.mesh.wall import patch_mesh

    seen = []
    real = rhjax.plot.stress_lines

    def spy(*args, **kwargs):
        seen.append(real(*args, **kwargs).get_clim())
        return seen[-1]

    monkeypatch.setattr(rhjax.plot, "stress_lines", spy)
    _, r = _wall_figure(tmp_path, patch_mesh(20.0, 2.5, 4.0, 4.0))
    assert seen == [(pytest.approx(r.min()), pytest.approx(r.max()))] * 2


def test_a_wide_wall_figure_keeps_its_x_label_inside_the_image(tmp_path):
    """Found by probing: the elongated wall's x-label touched the image's bottom edge (cut off). The saved box
    is the drawn one now, with a margin: the bottom rows are background."""
    import numpy as np
    from PIL import Image

    from rhjax.mesh.wall import rect_wall_mesh

    path, _ = _wall_figure(tmp_path, rect_wall_mesh(80.0, 20.0, 4.0, 2.0))
    image = np.asarray(Image.open(path).convert("L"))
    assert image[-4:].min() == 255 and image[:, :4].min() == 255 and image[:, -4:].min() == 255
    assert image[-20:].min() < 128  # the label itself is drawn, just above the margin
