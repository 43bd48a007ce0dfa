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
    (["run", "fig2a", "--set", "n_compartments=20000"],
     r"rhjax run fig2a needs about 48.8 GB of memory \(20000 compartments, .*\), more than the 16 GB available"),
    (["scan", "--e-ratio", "0.5:1:100", "--p-ratio", "1:3:100", "--h", "0.5", "--batch-size", "64"],
     r"rhjax scan of 10000 points needs about 114 GB of memory \(22,884 free wall dofs, .*, 64 at once\).*use a smaller "
     r"--batch-size or a coarser --h"),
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
        rhjax.run_scene("fig2a", {"n_compartments": 20000})
    monkeypatch.setattr(resources, "available_memory", lambda: 0.1e9)
    from rhjax.reproduce import reproduce

    with pytest.raises(ResourceError, match=r"reproduce --quick needs about .* GB of memory \(13 scenes, the largest"):
        reproduce(tmp_path / "out", quick=True, progress=False)
    assert not (tmp_path / "out" / "report.md").exists()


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
