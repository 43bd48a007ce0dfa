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
from rhjax.errors import ResourceError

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
    (["run", "uniform", "--set", "h=0.05"],
     r"rhjax run uniform needs about 134 GB of memory \(1,726,799 free wall dofs, 1.83e\+08 tangent entries, 1 "
     r"solve\(s\)\), more than the 16 GB available: use a coarser mesh or fewer compartments"),
    # RK4 keeps the dense 2N x 2N stability check: 48.8 GB; Rodas4 (the default) needs no dense Jacobian, only
    # its auxin is dense, and the time-stepped auxin (6 N x N matrices) is what no longer fits 16 GB
    (["run", "fig2a", "--set", "n_compartments=20000", "--set", "solver=rk4"],
     r"rhjax run fig2a needs about 48.8 GB of memory \(20000 compartments, .*RK4 steps.*\), more than the 16 GB "
     r"available"),
    (["run", "fig2a", "--set", "n_compartments=20000", "--set", "auxin_method=time"],
     r"rhjax run fig2a needs about 20.9 GB of memory \(20000 compartments, Rodas4, dense auxin \(time\)\), more "
     r"than the 16 GB available: use a coarser mesh or fewer compartments"),
    # a scan holds one point at a time (its batch is a continuation): the finest mesh is what cannot fit
    (["scan", "--e-ratio", "0.5:1:100", "--p-ratio", "1:3:100", "--h", "0.15", "--batch-size", "64"],
     r"rhjax scan of 10000 points needs about 16.7 GB of memory \(205,733 free wall dofs, .*\).*use a coarser --h"),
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
        cost = resources.scene_cost(scene, scene.resolve({"n_compartments": n}))
        dense = resources.scene_cost(scene, scene.resolve({"n_compartments": n, "solver": "rk4"}))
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
        resources.check_cost("scene fig2a", resources.scene_cost(get_scene("fig2a"), get_scene("fig2a").resolve({"dt": 1e-4, "solver": "rk4"})))


def test_default_runs_are_neither_refused_nor_announced(memory_16gb):
    from rhjax.scenes.registry import SCENES

    for name, scene in SCENES.items():
        cost = resources.scene_cost(scene, scene.resolve())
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
    both = resources.scenes_cost(scenes).seconds
    alone = sum(resources.scene_cost(s, p).seconds for s, p in scenes)
    assert both == pytest.approx(alone - resources.rop_mesh_seconds(286))


def test_reproduce_with_helpers_counts_both_processes_memory(tmp_path, monkeypatch):
    """With 2 helpers reproduce runs two scene processes at once: their memory adds up in the estimate; with
    none it is the largest scene's. Both refusals come before anything is written."""
    from rhjax.reproduce import reproduce
    from rhjax.scenes.registry import get_scene

    names = ["fig2a", "fig2b", "fig2c", "fig2d", "fig3a", "fig3b", "fig3c", "fig3d", "fig3e",
             "fig4a", "fig4b", "fig4c", "fig4d"]
    one = max(resources.scene_cost(get_scene(n), get_scene(n).resolve(quick=True)).memory for n in names)
    monkeypatch.setattr(resources, "available_memory", lambda: 1.2 * one)  # one process fits, two do not
    with pytest.raises(ResourceError, match=r"reproduce --quick needs about .*\(two processes\)"):
        reproduce(tmp_path / "out", quick=True, progress=False, helpers=2)
    assert not (tmp_path / "out" / "report.md").exists()
    monkeypatch.setattr(resources, "available_memory", lambda: 0.5 * one)
    with pytest.raises(ResourceError, match=r"reproduce --quick needs about") as info:
        reproduce(tmp_path / "out", quick=True, progress=False, helpers=0)
    assert "two processes" not in str(info.value)
