"""Issue 14 step 2, cost known before it is paid: a run's memory and time are estimated from its size before
anything is built (`rhjax.resources`); what cannot fit is refused with the estimate, a long run is announced,
and a run without progress of its own shows a bar over its estimated time (not with `--json`).

The available memory is fixed at 16 GB (this machine's) so that the refusals do not depend on the machine
running the tests; no test runs a solve (`run_scene` is replaced where a run would start).
"""

import time

import pytest

import rhjax
from rhjax import cli, resources
from rhjax.scenes import cost as scene_costs
from rhjax.errors import ParameterError, ResourceError

GB16 = 16e9


@pytest.fixture
def memory_16gb(monkeypatch):
    monkeypatch.setattr(resources, "available_memory", lambda: GB16)


class _WouldRun(Exception):
    pass


@pytest.fixture
def no_solve(monkeypatch):
    def stub(*args, **kwargs):
        raise _WouldRun

    monkeypatch.setattr("rhjax.scenes.run.run_scene", stub)


@pytest.mark.parametrize("args, message", [
    # (the dofs: `rhjax.mesh.wall.patch_free_dofs`, an upper bound; 206,955 real dofs at h = 0.15 for 218,050)
    (["run", "uniform", "--set", "h=0.05"],
     r"rhjax run uniform needs about 140 GB of memory \(1,801,420 free wall dofs, 1.91e\+08 tangent entries, 1 "
     r"solve\(s\)\), more than the 16 GB available: use a coarser mesh or fewer compartments"),
    # RK4 keeps the dense 2N x 2N stability check: 48.8 GB; Rodas4 (the default) needs no dense Jacobian, only
    # its auxin is dense, and the time-stepped auxin (6 N x N matrices) is what no longer fits 16 GB
    (["run", "fig2a", "--set", "n_compartments=20000", "--set", "solver=rk4"],
     r"rhjax run fig2a needs about 48.8 GB of memory \(20000 compartments, .*RK4 steps.*\), more than the 16 GB "
     r"available"),
    (["run", "fig2a", "--set", "n_compartments=20000", "--set", "auxin_method=time"],
     r"rhjax run fig2a needs about 20.9 GB of memory \(20000 compartments, Rodas4, dense auxin \(time\)\), more "
     r"than the 16 GB available: use a coarser mesh or fewer compartments"),
    # found by probing: estimated at 94,644 dofs (8.1 GB), it started meshing 1,492,098 and grew past 10 GB
    (["run", "fig3b", "--set", "grading=50", "--set", "h=0.5"],
     r"rhjax run fig3b needs about 118 GB of memory \(1,514,540 free wall dofs, 1.61e\+08 tangent entries, 2 "
     r"solve\(s\), ~65 Newton steps \(load continuation at grading 50\)\), more than the 16 GB available"),
    # a scan holds one point at a time (its batch is a continuation): the finest mesh is what cannot fit
    (["scan", "--e-ratio", "0.5:1:100", "--p-ratio", "1:3:100", "--h", "0.15", "--batch-size", "64"],
     r"rhjax scan of 10000 points needs about 17.6 GB of memory \(218,050 free wall dofs, .*\).*use a coarser --h"),
])
def test_what_cannot_fit_in_memory_is_refused_with_the_estimate(args, message, memory_16gb, no_solve, tmp_path,
                                                                capsys):
    out = tmp_path / "r.h5"
    assert cli.main([*args, "--out", str(out), "--json"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rhjax: error: ") and "Traceback" not in err
    import re

    assert re.search(message, err), err
    assert list(tmp_path.iterdir()) == []  # refused before any file, lock included


def test_run_scene_and_reproduce_refuse_before_building_anything(memory_16gb, tmp_path, monkeypatch):
    with pytest.raises(ResourceError, match=r"scene fig2a needs about 48.8 GB of memory \(20000 compartments"):
        rhjax.run_scene("fig2a", {"n_compartments": 20000, "solver": "rk4"})
    # the default Rodas4 fig2a at the largest cell allowed fits 16 GB (14.5 GB, 12.8 GB of it the dense auxin), not 8
    monkeypatch.setattr(resources, "available_memory", lambda: 8e9)
    with pytest.raises(ResourceError, match=r"scene fig2a needs about 14.5 GB of memory \(20000 compartments, Rodas4, "
                                            r"dense auxin \(direct\)\), more than the 8 GB available"):
        rhjax.run_scene("fig2a", {"n_compartments": 20000})
    monkeypatch.setattr(resources, "available_memory", lambda: 0.1e9)
    from rhjax.reproduce import reproduce

    with pytest.raises(ResourceError, match=r"reproduce --quick needs about .* GB of memory \(13 scenes, the largest"):
        reproduce(tmp_path / "out", quick=True, progress=False)
    assert not (tmp_path / "out" / "report.md").exists()


# Peak resident memory (MB) of `rhjax.run_scene(scene, {"n_compartments": N})` in a fresh process, compiled cold
# (`python benchmarks/rop_memory.py --sizes 286,1000,2000,4000 --scenes fig2a,fig2c`, this 2-core machine, PARDISO)
RODAS4_PEAK_MB = {("fig2a", 286): 548, ("fig2a", 1000): 569, ("fig2a", 2000): 760, ("fig2a", 4000): 767,
                  ("fig2c", 286): 531, ("fig2c", 1000): 533, ("fig2c", 2000): 531, ("fig2c", 4000): 566}


def test_the_rodas4_estimate_covers_the_measured_peak_and_is_below_the_dense_one():
    from rhjax.scenes.registry import get_scene

    for (name, n), measured in RODAS4_PEAK_MB.items():
        scene = get_scene(name)
        cost = scene_costs.scene_cost(scene, scene.resolve({"n_compartments": n}))
        dense = scene_costs.scene_cost(scene, scene.resolve({"n_compartments": n, "solver": "rk4"}))
        assert "Rodas4" in cost.basis and "RK4" in dense.basis
        assert measured * 1e6 <= cost.memory <= 3 * measured * 1e6, (name, n, cost.memory / 1e6, measured)
        assert cost.memory < dense.memory, (name, n, cost.memory / 1e6, dense.memory / 1e6)
    # beyond the measurements: the Rodas4 path's own storage grows as N^1.5, the dense auxin as N²
    fig2a, fig2c = (resources.rop_cost(20000, solver="rodas4", auxin=a).memory for a in ("direct", "constant"))
    assert fig2c < 2e9 < 14e9 < fig2a < 15e9 < resources.rop_cost(20000).memory / 3


@pytest.mark.slow
def test_the_rodas4_estimate_covers_a_fresh_measurement():
    """A fig2a run of 2,000 compartments (the host sparse LU and the dense auxin) in a fresh process, compiled
    cold: its peak resident memory is below the estimate, and the estimate within 3x of it (~2 min here)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import rop_memory  # noqa: E402  (benchmarks/rop_memory.py)

    row = rop_memory.measure("fig2a", 2000)
    assert row["converged"] == 1.0 and row["basis"].startswith("2000 compartments, Rodas4"), row
    assert row["peak_MB"] <= row["estimate_MB"] <= 3 * row["peak_MB"], row


def test_a_long_run_is_announced_with_its_estimate(memory_16gb, no_solve, tmp_path, capsys):
    with pytest.raises(_WouldRun):
        cli.main(["run", "fig2a", "--set", "solver=rk4", "--set", "dt=1e-4", "--out", str(tmp_path / "r.h5"), "--json"])
    err = capsys.readouterr().err
    assert ("rhjax: warning: rhjax run fig2a is estimated to take about 67 min (286 compartments, ~2e+07 RK4 "
            "steps of dt = 0.0001 s") in err, err
    from rhjax.scenes.registry import get_scene

    with pytest.warns(resources.CostWarning, match=r"scene fig2a is estimated to take about 67 min"):
        resources.check_cost("scene fig2a", scene_costs.scene_cost(get_scene("fig2a"), get_scene("fig2a").resolve({"dt": 1e-4, "solver": "rk4"})))


def test_default_runs_are_neither_refused_nor_announced(memory_16gb):
    from rhjax.scenes.registry import SCENES

    for name, scene in SCENES.items():
        cost = scene_costs.scene_cost(scene, scene.resolve())
        assert cost.memory < 4e9 and cost.seconds < resources.WARN_SECONDS, (name, cost)


def test_progress_over_the_estimate_on_stderr_and_silent_when_disabled(capsys):
    with resources.progress(30.0, "fig3b", enabled=True, minimum=10.0):
        time.sleep(1.3)
    err = capsys.readouterr().err
    assert "fig3b (estimated)" in err and "of ~30 s" in err, err
    with resources.progress(30.0, "fig3b", enabled=False):
        time.sleep(0.1)
    with resources.progress(5.0, "fig3b", enabled=True, minimum=10.0):  # short runs: no bar
        pass
    assert capsys.readouterr().err == ""


def test_the_cell_mesh_is_costed_once_per_mesh():
    """Building a large cell mesh takes longer than its Rodas4 solve (46 s at 3,000 compartments, measured):
    the estimate holds it, so a 20,000-compartment run is announced, and several scenes on one mesh pay it once."""
    from rhjax.scenes.registry import get_scene

    assert resources.rop_mesh_seconds(3000) >= 45.9  # measured 2026-12-18 (resources.ROP_MESH_SECONDS)
    big = resources.rop_cost(20000, solver="rodas4", auxin="constant")
    assert big.seconds > resources.WARN_SECONDS > resources.rop_cost(286, solver="rodas4").seconds
    scenes = [(get_scene(n), get_scene(n).resolve()) for n in ("fig2b", "fig2c")]
    both = scene_costs.scenes_cost(scenes).seconds
    alone = sum(scene_costs.scene_cost(s, p).seconds for s, p in scenes)
    assert both == pytest.approx(alone - resources.rop_mesh_seconds(286))


def test_reproduce_with_helpers_counts_both_processes_memory(tmp_path, monkeypatch):
    """With 2 helpers reproduce runs two scene processes at once: their memory adds up in the estimate; with
    none it is the largest scene's. Both refusals come before anything is written."""
    from rhjax.reproduce import reproduce
    from rhjax.scenes.registry import get_scene

    names = ["fig2a", "fig2b", "fig2c", "fig2d", "fig3a", "fig3b", "fig3c", "fig3d", "fig3e",
             "fig4a", "fig4b", "fig4c", "fig4d"]
    one = max(scene_costs.scene_cost(get_scene(n), get_scene(n).resolve(quick=True)).memory for n in names)
    monkeypatch.setattr(resources, "available_memory", lambda: 1.2 * one)  # one process fits, two do not
    with pytest.raises(ResourceError, match=r"reproduce --quick needs about .*\(two processes\)"):
        reproduce(tmp_path / "out", quick=True, progress=False, helpers=2)
    assert not (tmp_path / "out" / "report.md").exists()
    monkeypatch.setattr(resources, "available_memory", lambda: 0.5 * one)
    with pytest.raises(ResourceError, match=r"reproduce --quick needs about") as info:
        reproduce(tmp_path / "out", quick=True, progress=False, helpers=0)
    assert "two processes" not in str(info.value)


# Walls cheap to mesh (< 1 s each) across the scenes' ranges: the old estimate, linear in grading, had 20,540 for
# the 118,590 dofs of h = 2, grading 50 (the annulus R..1.5R is meshed at h/grading throughout: grading²)
@pytest.mark.parametrize("kind, args", [
    ("patch", dict(size=20.0, radius=2.5, h=1.0, grading=4.0)),
    ("patch", dict(size=20.0, radius=2.5, h=2.0, grading=50.0)),
    ("patch", dict(size=20.0, radius=2.5, h=4.0, grading=25.0)),
    ("patch", dict(size=20.0, radius=6.0, h=1.0, grading=4.0)),
    ("patch", dict(size=50.0, radius=15.0, h=5.0, grading=10.0)),
    ("patch", dict(size=100.0, radius=2.5, h=5.0, grading=50.0, annulus_ratio=None)),
    ("patch", dict(size=1.0, radius=0.05, h=0.05, grading=10.0)),
    ("rect", dict(length=80.0, width=20.0, h=2.0, grading=50.0)),
    ("rect", dict(length=80.0, width=20.0, h=1.0, grading=2.0)),
])
def test_the_wall_dofs_estimate_bounds_the_real_mesh(kind, args, memory_16gb):
    from rhjax.mesh.wall import patch_mesh, rect_wall_mesh

    if kind == "patch":
        patch = {k: args[k] for k in ("radius", "annulus_ratio") if k in args}
        estimate = scene_costs.wall_dofs(args["size"], args["h"], args["grading"], **patch)
        real = patch_mesh.__wrapped__(**args).n_free_dofs
    else:
        estimate = scene_costs.wall_dofs(h=args["h"], grading=args["grading"], length=args["length"], width=args["width"])
        real = rect_wall_mesh.__wrapped__(**args).n_free_dofs
    assert real <= estimate <= 1.3 * real, (estimate, real)


def test_a_scene_is_costed_on_its_patch_radius():
    from rhjax.mesh.wall import patch_mesh
    from rhjax.scenes.registry import get_scene

    scene = get_scene("fig3b")
    big = scene_costs.scene_cost(scene, scene.resolve({"radius": 6.0}))
    assert big.basis.startswith(f"{scene_costs.wall_dofs(20.0, 1.0, 4.0, radius=6.0):,} free wall dofs")
    assert big.memory > scene_costs.scene_cost(scene, scene.resolve()).memory
    assert scene_costs.wall_dofs(20.0, 1.0, 4.0, radius=6.0) >= patch_mesh(20.0, 6.0, h=1.0).n_free_dofs


def _progress(seconds, **kwargs):
    with resources.progress(seconds, "x", **kwargs):
        pass


@pytest.mark.parametrize("call, message", [
    # found by probing: each was a raw error (or, for NaN memory, passed the memory check)
    (lambda: resources.check_cost("x", resources.Cost(float("nan"), 1.0, "b")),
     r"parameter 'memory' = nan: must be finite, in \[0, inf\)"),
    (lambda: resources.check_cost("x", "cost"), r"check_cost: parameter 'cost' must be a Cost, got str"),
    (lambda: resources.shell_cost(float("nan")), r"parameter 'dofs' = nan: must be an integer in \[1, inf\)"),
    (lambda: resources.shell_cost(100, solver="foo"),
     r"parameter 'solver' = 'foo': must be one of \['auto', 'banded', 'dense', 'pardiso', 'superlu'\]"),
    (lambda: resources.rop_cost(-5), r"parameter 'n' = -5: must be an integer in \[1, inf\)"),
    (lambda: resources.rop_cost(0), r"parameter 'n' = 0: must be an integer in \[1, inf\)"),
    (lambda: resources.rop_cost(100, solver="rodas4", auxin="foo"),
     r"parameter 'auxin' = 'foo': must be one of \['constant', 'direct', 'time'\]"),
    # the names are checked where they are known, the scene's and solve_rop's (rhjax.resources imports neither)
    (lambda: resources.rop_cost(100, solver=5), r"parameter 'solver' = 5: must be a solver name"),
    (lambda: resources.rop_cost(100, dt=-1.0), r"parameter 'dt' = -1: must be in \[0, inf\)"),
    (lambda: scene_costs.wall_dofs(20.0, h=0), r"parameter 'h' = 0: must be in \(0, 5\]"),
    (lambda: scene_costs.wall_dofs(20.0, grading=60.0), r"parameter 'grading' = 60: must be in \[1, 50\]"),
    (lambda: scene_costs.wall_dofs(), r"wall_dofs: give the side 'size' of a patch wall, or 'length' and 'width'"),
    (lambda: scene_costs.wall_dofs(h=1.0, length=80.0, width=20.0, radius=2.0),
     r"a rectangle has no patch, got radius"),
    (lambda: _progress(float("nan")), r"parameter 'seconds' = nan: must be finite, in \[0, inf\)"),
    (lambda: _progress(float("inf")), r"parameter 'seconds' = inf: must be finite, in \[0, inf\)"),
    (lambda: _progress(30.0, enabled="yes"), r"parameter 'enabled' = 'yes': must be True or False"),
])
def test_the_cost_helpers_refuse_bad_arguments_by_name(call, message):
    with pytest.raises(ParameterError, match=message):
        call()


def test_the_dense_and_other_rop_solvers_keep_their_costs():
    # explicit solvers other than RK4 are costed as RK4 (explicit steps, the dense stability check), as before
    assert resources.rop_cost(286, solver="tsit5") == resources.rop_cost(286)
    assert resources.rop_cost(286, solver="rodas4").basis == "286 compartments, Rodas4, dense auxin (direct)"


# `rhjax run SCENE --set grading=G --json` on this 2-core box (2026-12-25): wall_time (s), newton_iterations
SHELL_GRADED_RUNS = {("fig3a", 10.0): (23.9, 54), ("fig3a", 25.0): (59.9, 63), ("uniform", 10.0): (33.0, 55)}


def test_a_graded_wall_is_costed_with_its_load_continuation():
    """Found by probing: fig3a at grading 50 was estimated at 41 s and ran past 280 s, the bar at 100 %: a strongly
    graded mesh needs the load continuation (6-10 load steps, 54-63 Newton steps against the 6 costed)."""
    from rhjax.scenes.registry import get_scene

    for (name, grading), (seconds, newton) in SHELL_GRADED_RUNS.items():
        scene = get_scene(name)
        cost = scene_costs.scene_cost(scene, scene.resolve({"grading": grading}))
        assert seconds <= cost.seconds <= 4 * seconds and f"~{resources.SHELL_CONTINUATION_NEWTON_STEPS} Newton steps" \
            in cost.basis and newton <= resources.SHELL_CONTINUATION_NEWTON_STEPS, (name, grading, cost)
    fig3a = get_scene("fig3a")
    assert scene_costs.scene_cost(fig3a, fig3a.resolve({"grading": 50.0})).seconds > resources.WARN_SECONDS
    assert "Newton steps" not in scene_costs.scene_cost(fig3a, fig3a.resolve()).basis  # grading 4: one load step
