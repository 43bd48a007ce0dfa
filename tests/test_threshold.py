"""Threshold search: the gradient (safeguarded Newton) root agrees with bisection with fewer solves; scans."""

import numpy as np
import pytest

from rhjax.wall import shell_point_fn, wall_model
from rhjax.scan import batched, run_scan
from rhjax.threshold import bisection, threshold_curve, threshold_pressure, threshold_stiffness


@pytest.fixture(scope="module")
def model():
    return wall_model(h=4.0)


def test_newton_agrees_with_bisection_in_fewer_solves(model):
    r = threshold_pressure(0.7, model=model, P0=1.5)
    b = bisection(0.7, model=model, bracket=(1.0, 4.0), xtol=1e-9)
    print(f"P* newton {r.value:.12f} ({r.forward_solves} solves)  bisection {b.value:.12f} ({b.forward_solves} solves)")
    assert r.converged and b.converged
    assert abs(r.value - b.value) <= 2e-9
    assert abs(r.residual) <= 1e-11
    assert r.forward_solves <= 8 < b.forward_solves
    # the level "uniform" is the uniform wall's alignment, one extra solve
    ru = threshold_pressure(0.7, model=model, level="uniform", P0=r.value)
    assert ru.level_solves == 1 and ru.value > r.value


def test_curve_continuation_and_stiff_patch(model):
    c = threshold_curve([0.6, 0.7, 0.8], model=model, P0=2.0)
    print("curve", c["P_star"], c["forward_solves"])
    assert c["converged"].all()
    assert np.all(np.diff(c["P_star"]) < 0)  # softer patch needs more pressure
    assert c["forward_solves"][1:].max() <= 4  # the tangent predictor lands close
    s = threshold_stiffness(model=model, E0=1.5, bounds=(0.5, 20.0))
    print(f"stiff patch alone: alignment = 0 at E_ratio {s.value:.8f} ({s.forward_solves} solves)")
    assert s.converged and 0.5 < s.value < 1.5


def test_curve_on_new_ratios_compiles_nothing(model):
    """A second threshold curve on the same model, at other E ratios, reuses every compiled program: the
    parameters are traced arrays, never static values."""
    import jax

    threshold_curve([0.7, 0.8], model=model, P0=2.0)
    events = []
    recording = [True]

    def listener(event, duration, **kw):
        if recording[0] and event in ("/jax/core/compile/jaxpr_trace_duration",
                                      "/jax/core/compile/backend_compile_duration"):
            events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        c = threshold_curve([0.65, 0.75], model=model, P0=2.0)
        assert c["converged"].all()
        assert events == [], events
        jax.jit(lambda v: v * 0.123 + 4.56)(1.0)  # the listener does see a compile
        assert events
    finally:
        recording[0] = False


def test_ratio_ranges_are_the_scene_ranges(model):
    from rhjax.errors import ParameterError

    with pytest.raises(ParameterError, match="E_ratio"):
        threshold_pressure(1e-4, model=model)


def test_scan_compiles_once_and_matches_pointwise(model, tmp_path):
    traces = []
    point = shell_point_fn(model)

    def counted(p):
        traces.append(1)
        return point(p)

    fn = batched(counted, shard=False)
    axes = {"E_ratio": np.array([0.7, 1.0]), "P_ratio": np.array([1.5, 2.5])}
    out = run_scan("shell", counted, axes, tmp_path / "s.h5", batch_size=3, progress=False, batch_fn=fn)
    assert len(traces) == 1 and out["done"].all() and (out["converged"] == 1).all()
    for i, e in enumerate(axes["E_ratio"]):
        for j, p in enumerate(axes["P_ratio"]):
            a, _, _ = model.alignment_value(model.params(E_ratio=e, P_ratio=p))
            assert out["alignment"][i, j] == pytest.approx(a, abs=1e-10)


def test_cli_ranges_and_help():
    from rhjax.cli import build_parser, main
    from rhjax.cli import parse_range
    from rhjax.errors import ParameterError

    assert parse_range("0.5:1:3", "e-ratio").tolist() == [0.5, 0.75, 1.0]
    assert parse_range("0.7", "e-ratio").tolist() == [0.7]
    for bad in ("1:2", "a:b:3", "1:2:0", "-1:1:3"):
        with pytest.raises(ParameterError, match="e-ratio"):
            parse_range(bad, "e-ratio")
    assert main(["scan", "--e-ratio", "1:2", "--p-ratio", "1:2:2", "--out", "/tmp/never.h5"]) == 2
    text = build_parser()._subparsers._group_actions[0].choices["threshold"].format_help()
    assert "--level" in text and "uniform" in text


def test_search_bounds_and_level_outside_their_ranges_are_refused_before_a_solve():
    """(found by probing: E_ratio = 1024 was refused mid-search after solves; level had no range in Python)"""
    import rhjax
    from rhjax.errors import ParameterError
    from rhjax.threshold import bisection, threshold_pressure, threshold_stiffness

    model = rhjax.wall_model(h=5.0)
    with pytest.raises(ParameterError, match=r"parameter 'bounds' = \(0.5, 1000000.0\): parameter 'E_ratio' = 1e\+06"):
        threshold_stiffness(model=model, bounds=(0.5, 1e6), level=0.9)
    with pytest.raises(ParameterError, match=r"parameter 'bounds' = \(-1.0, 5.0\): parameter 'P_ratio' = -1"):
        threshold_pressure(1.3, model=model, bounds=(-1.0, 5.0), P0=1.0)
    with pytest.raises(ParameterError, match=r"parameter 'bracket' = \(0.0001, 4.0\): parameter 'P_ratio'"):
        bisection(0.7, model=model, bracket=(1e-4, 4.0))
    with pytest.raises(ParameterError, match=r"parameter 'level' = 3: must be in \[-1, 1\]"):
        threshold_pressure(0.7, model=model, level=3.0)


def test_the_uniform_level_is_the_uniform_walls_whatever_the_callers_ratios():
    """`level="uniform"` is the alignment of the uniform wall (E_ratio = P_ratio = 1) under the caller's other
    parameters. Found by a mutation audit: a level that reset E_ratio only (keeping the caller's P_ratio)
    passed every test, since each passed `model.params()`, whose P_ratio is already 1."""
    from rhjax.threshold import alignment_level
    from rhjax.wall import wall_model

    model = wall_model(h=4.0)
    uniform = alignment_level(model, "uniform")[0]
    for theta in (model.params(E_ratio=0.7, P_ratio=2.0), model.params(P_ratio=3.0)):
        assert alignment_level(model, "uniform", theta)[0] == pytest.approx(uniform, abs=1e-10)
    assert alignment_level(model, "uniform", model.params(turgor=0.3))[0] != pytest.approx(uniform, abs=1e-6)


def test_a_search_without_a_root_returns_nan_not_the_bound_it_stopped_at(model):
    """Found by probing: `threshold_pressure(0.3, ..., throw=False)` returned `value = 20.0` (the search's upper
    bound) with `converged = False`, which reads as a root; `threshold_curve` has NaN there. The point tried
    closest to the level is `best`. Also: a `tangent0` without its `u0` was dropped silently, and a bad entry of
    `threshold_curve`'s ratios was named 'E_ratio'."""
    from rhjax.errors import ParameterError

    r = threshold_pressure(0.3, model=model, level=0.9, max_solves=4, throw=False)
    assert not r.converged and np.isnan(r.value)
    assert r.best in [x for x, _ in r.history] and abs(r.residual) == min(abs(f) for _, f in r.history)
    ok = threshold_pressure(0.7, model=model, P0=1.5)
    assert ok.converged and ok.value == ok.best
    with pytest.raises(ParameterError, match="'tangent0' is the tangent at 'u0'"):
        threshold_pressure(0.7, model=model, tangent0=ok.tangent)
    with pytest.raises(ParameterError, match=r"parameter 'E_ratios\[1\]' = nan"):
        threshold_curve([0.7, float("nan")], model=model)
