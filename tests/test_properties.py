"""Issue 14 "Must show": random values, shapes and types fed to the cheap public functions and to the command
line's parsing give a named rhjax error or a finite result — never a traceback of another exception, a NaN or a
negative concentration.

Kept fast for the default tier: few examples per property, no deadline (a first call may compile), meshes of at
most 48 compartments, and the CLI's `run` stopped where the solve would begin (`run_scene` replaced by a stub),
so no solve runs.
"""

import contextlib
import io
import math
import tempfile

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import rhjax  # noqa: E402
from rhjax import cli  # noqa: E402
from rhjax.errors import RhjaxError  # noqa: E402
from rhjax.scenes.registry import SCENES, get_scene  # noqa: E402
from rhjax.spec import check_params, specs  # noqa: E402

FAST = settings(max_examples=25, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

#: Anything a user might pass where a number is expected.
numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e3, 1e3), st.integers(-10**6, 10**6))
anything = st.one_of(
    numbers, st.booleans(), st.none(), st.text(max_size=6), st.complex_numbers(max_magnitude=10),
    st.lists(numbers, max_size=3), st.lists(st.lists(numbers, max_size=2), max_size=2),
    st.builds(lambda s, v: np.full(s, v), st.lists(st.integers(0, 3), max_size=2).map(tuple), st.floats(-5, 5)),
    st.dictionaries(st.text(max_size=3), numbers, max_size=2),
)


def _finite(*arrays) -> bool:
    return all(np.all(np.isfinite(np.asarray(a, float))) for a in arrays)


class Outcomes:
    """Counts the examples of a property that took its "valid result" branch: a property whose every example
    ended in a named error would check nothing of the results, so each test asserts that some did not."""

    def __init__(self):
        self.valid = 0

    def check(self):
        assert self.valid > 0, "every example ended in an error: the result checks never ran"


def test_cell_mesh_gives_a_finite_mesh_or_a_named_error():
    seen = Outcomes()

    @FAST
    @given(n=st.one_of(st.integers(16, 48), anything), aspect=st.one_of(st.floats(0.5, 3.0), anything),
           seed=st.one_of(st.integers(0, 5), anything))
    @example(n=24, aspect=1.5, seed=0)  # a valid one always among them (16 compartments is the least allowed)
    def prop(n, aspect, seed):
        try:
            mesh = rhjax.cell_mesh(n, aspect=aspect, seed=seed)
        except RhjaxError:
            return
        assert mesh.n == int(n) and _finite(mesh.vertices, mesh.centroids, mesh.area) and np.all(mesh.area > 0)
        seen.valid += 1

    prop()
    seen.check()


def _model_params(cls, names, values):
    return cls(**dict(zip(names, values)))


@pytest.mark.parametrize("cls_name", ["RopParams", "AuxinParams", "WallParams", "CoupledParams"])
def test_parameter_classes_accept_valid_values_and_name_the_bad_ones(cls_name):
    cls = getattr(rhjax, cls_name)
    names = list(specs(cls))
    seen = Outcomes()

    @FAST
    @given(picked=st.lists(st.sampled_from(names), min_size=1, max_size=3, unique=True), data=st.data())
    def prop(picked, data):
        values = [data.draw(anything) for _ in picked]
        try:
            params = check_params(_model_params(cls, picked, values))
        except RhjaxError as exc:
            assert any(f"'{n}" in str(exc) for n in picked), str(exc)  # the message names the parameter
            return
        for n in names:
            v = np.asarray(getattr(params, n), float)
            assert _finite(v)
            s = specs(cls)[n]
            assert (s.lo is None or np.all(v >= s.lo)) and (s.hi is None or np.all(v <= s.hi))
        seen.valid += 1

    prop()
    seen.check()


@pytest.fixture(scope="module")
def small_cell():
    return rhjax.cell_mesh(24, aspect=1.5)


rates = st.one_of(st.floats(0.0, 50.0), st.floats(-1.0, 1.0),
                  st.sampled_from([0.0, 1e-300, 1e6, 1e300, math.nan, math.inf]))  # 1e6: RATE_MAX, the upper end


def test_auxin_equilibrium_is_finite_and_nonnegative_or_a_named_error(small_cell):
    seen = Outcomes()

    # five rates each valid with probability ~2/3: 100 examples so that some take the valid branch
    @settings(FAST, max_examples=100)
    @given(D_a=rates, t=rates, s_in=rates, s_out=rates, q=rates)
    def prop(D_a, t, s_in, s_out, q):
        try:
            A = rhjax.auxin_equilibrium(small_cell, rhjax.AuxinParams(D_a=D_a, t=t, s_in=s_in, s_out=s_out, q=q))
        except RhjaxError:
            return
        A = np.asarray(A)
        assert A.shape == (small_cell.n,) and _finite(A), A
        assert A.min() >= -1e-12 * max(1.0, A.max()), A.min()
        seen.valid += 1

    prop()
    seen.check()


scene_names = st.one_of(st.sampled_from(sorted(SCENES)), st.text(max_size=8))


def test_scene_resolve_gives_checked_values_or_a_named_error():
    seen = Outcomes()

    @FAST
    @given(name=scene_names, data=st.data())
    def prop(name, data):
        try:
            scene = get_scene(name)
        except RhjaxError as exc:
            assert "unknown scene" in str(exc)
            return
        specs_ = scene.specs()
        key = data.draw(st.one_of(st.sampled_from(sorted(specs_)), st.text(max_size=5)))
        # the parameter's own default among the draws, so that some examples resolve (and are checked)
        value = data.draw(st.one_of(st.just(specs_[key].default), anything) if key in specs_ else anything)
        try:
            params = scene.resolve({key: value})
        except RhjaxError as exc:
            assert f"'{key}" in str(exc), str(exc)
            return
        assert set(params) == set(scene.specs())
        seen.valid += 1

    prop()
    seen.check()


class _WouldRun(Exception):
    """Raised by the stub in place of `run_scene`: the command line accepted its input."""


def _run_cli(argv):
    """`cli.main(argv)` with the solve replaced by `_WouldRun`: `(status, stderr)`; status `"ran"` when every
    input was accepted."""
    err = io.StringIO()

    def stub(*args, **kwargs):
        raise _WouldRun

    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        mp.setattr("rhjax.scenes.run.run_scene", stub)
        try:
            status = cli.main(argv)
        except _WouldRun:
            status = "ran"
        except SystemExit as exc:  # argparse's own usage errors: exit 2 with a message, no traceback
            status = exc.code
    return status, err.getvalue()


values_text = st.one_of(st.text(max_size=8), numbers.map(repr), numbers.map(str),
                        st.sampled_from(["1_0", "nan", "-inf", "1e400", "0x10", " 3 ", "", "true", "rk4", "1/2"]))


@FAST
@given(scene=st.sampled_from(["fig2a", "fig2c", "fig3b", "coupled-soft"]), data=st.data())
def test_cli_set_parsing_accepts_or_exits_2_with_a_message(scene, data):
    names = sorted(get_scene(scene).specs())
    item = data.draw(st.one_of(st.builds(lambda n, v: f"{n}={v}", st.sampled_from(names), values_text),
                               st.text(max_size=10)))
    with tempfile.TemporaryDirectory() as tmp:
        status, err = _run_cli(["run", scene, "--set", item, "--no-figure", "--json", "--out", f"{tmp}/r.h5"])
    assert "Traceback" not in err
    assert status == "ran" or (status == 2 and "error: " in err), (status, err)


@FAST
@given(text=st.one_of(values_text, st.builds(lambda a, b, n: f"{a}:{b}:{n}", values_text, values_text, values_text),
                      st.builds(lambda a, b, n: f"{a}:{b}:{n}", st.floats(0.1, 5), st.floats(0.1, 5),
                                st.integers(-2, 10))))
def test_scan_range_parsing_gives_finite_positive_values_or_a_named_error(text):
    try:
        vals = cli.parse_range(text, "e-ratio")
    except RhjaxError as exc:
        assert str(exc).startswith("--e-ratio "), str(exc)
        return
    assert vals.ndim == 1 and 1 <= vals.size <= cli.MAX_RANGE_POINTS and _finite(vals) and np.all(vals > 0)
