"""The benchmark scripts refuse bad options before any work, run the checkout they compare with, write atomically.

Bad options: each script runs as a subprocess and must stop in its parser (exit 2, one line naming the option and
its valid range, no traceback) in the seconds its imports take. `tests/test_benchmarks_quick.py` runs the quick modes
themselves; here the helpers of `benchmarks/_common.py` and `benchmarks/hard_cases.py` are called directly.
"""

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
sys.path.insert(0, str(BENCH))

import _common  # noqa: E402  (benchmarks/_common.py)
import hard_cases  # noqa: E402  (benchmarks/hard_cases.py)


def _script(script, *args, timeout=120):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    return subprocess.run([sys.executable, str(BENCH / script), *map(str, args)], cwd="/tmp", env=env,
                          capture_output=True, text=True, timeout=timeout)


def _fake_checkout(folder: Path) -> Path:
    """A folder that passes `checkout` (it holds rhjax/__init__.py) but holds nothing of rhjax."""
    (folder / "rhjax").mkdir(parents=True)
    (folder / "rhjax" / "__init__.py").write_text("")
    return folder


NOT_A_CHECKOUT = "not a checkout of rhjax (no rhjax/__init__.py there)"
COUNT = "must be an integer in [1, inf)"
H_RANGE = "must be in [0.05, 5]"  # the 20 µm wall's mesh size, as `rhjax run --set h=` (`wall_h_spec(20)`)

BAD = [  # (script, arguments; {missing} is a folder that does not exist, {empty} one without rhjax), message
    ("rop_fast.py", ["--scaling", "286", "--previous", "{missing}"], "--previous {missing}: " + NOT_A_CHECKOUT),
    ("rop_fast.py", ["--scaling", "286", "--previous", "{empty}"], "--previous {empty}: " + NOT_A_CHECKOUT),
    ("rop_fast.py", ["--previous", "{empty}"], "--previous is only used with --scaling"),
    ("rop_fast.py", ["--scaling", "286,10"], "parameter '--scaling' = 10: must be an integer in [20, 20000]"),
    ("rop_fast.py", ["--rk4-batch", "0"], "parameter '--rk4-batch' = 0: " + COUNT),
    ("wall_speed.py", ["--baseline", "{missing}"], "--baseline {missing}: " + NOT_A_CHECKOUT),
    ("wall_speed.py", ["--batch", "2", "--previous", "{empty}"], "--previous {empty}: " + NOT_A_CHECKOUT),
    ("wall_speed.py", ["--batch", "0"], "parameter '--batch' = 0: " + COUNT),
    ("first_result.py", ["--previous", "{missing}"], "--previous {missing}: " + NOT_A_CHECKOUT),
    ("first_result.py", ["--h", "4,0"], "parameter '--h' = 0: " + H_RANGE),
    ("fit_jacobian.py", ["--previous", "{missing}"], "--previous {missing}: " + NOT_A_CHECKOUT),
    ("fit_jacobian.py", ["--previous", "{missing}", "--repeats", "0"], "parameter '--repeats' = 0: " + COUNT),
    ("rop_memory.py", ["--sizes", "-5"], "parameter '--sizes' = -5: must be an integer in [20, 20000]"),
    ("rop_memory.py", ["--sizes", "286,2.5"], "parameter '--sizes': cannot read '2.5' as int"),
    ("rop_memory.py", ["--scenes", "fig3b"], "scene 'fig3b' (shell) has no compartments"),
    ("rop_memory.py", ["--set", "solver=\"zz\""], "parameter 'solver' = 'zz': must be one of"),
    ("dask_scan.py", ["--batch", "0"], "parameter '--batch' = 0: " + COUNT),
    ("dask_scan.py", ["--more", "0"], "parameter '--more' = 0: " + COUNT),
    ("dask_scan.py", ["--more", "6"], "parameter '--more' = 6: must be a multiple of 4"),
    ("dask_scan.py", ["--h", "-1"], "parameter '--h' = -1: " + H_RANGE),
    ("hard_cases.py", ["--quick", "--only", "zzz"], "--only 'zzz' matches no case; names start with shell/ or rop/, "
                                                    "e.g. shell/E_ratio=0.05"),
    ("hard_cases.py", ["--quick", "--only", "shell/h=0.7"], "shell/h=0.7 only run without --quick"),
]


@pytest.mark.parametrize("script,args,message", BAD, ids=[f"{s} {' '.join(a)}" for s, a, _ in BAD])
def test_bad_options_are_refused_by_the_parser(tmp_path, script, args, message):
    where = {"missing": tmp_path / "does_not_exist", "empty": tmp_path}
    out = tmp_path / "out"
    p = _script(script, *[a.format(**where) for a in args], "--out", out)
    assert p.returncode == 2, p.stdout[-2000:] + p.stderr[-2000:]
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith(f"{script}: error: ") and message.format(**where) in last, p.stderr
    assert "Traceback" not in p.stderr and not (out.exists() and any(out.iterdir()))


def test_an_unwritable_out_folder_is_refused_before_the_run(tmp_path):
    (tmp_path / "file").write_text("")
    p = _script("rop_controller_check.py", "--quick", "--out", tmp_path / "file" / "sub")
    assert p.returncode == 2 and "error: --out " in p.stderr.strip().splitlines()[-1], p.stderr


class _Parser:
    def error(self, message):
        raise ValueError(message)


def test_checkout_needs_rhjax_init(tmp_path):
    ap = _Parser()
    assert _common.checkout(ap, "--previous", "") == ""
    with pytest.raises(ValueError, match=r"--previous .*: not a checkout of rhjax"):
        _common.checkout(ap, "--previous", str(tmp_path))
    _fake_checkout(tmp_path)
    assert _common.checkout(ap, "--previous", str(tmp_path / ".." / tmp_path.name)) == str(tmp_path.resolve())


def _proc(returncode=0, stdout="", stderr=""):
    return SimpleNamespace(returncode=returncode, stdout=stdout, stderr=stderr)


def test_a_failed_worker_is_reported_by_its_last_error_line():
    err = ('Traceback (most recent call last):\n  File "<string>", line 20, in <module>\nSCRIPT LINE\n'
           "rhjax.errors.ParameterError: parameter 'n_compartments' = -5: must be an integer in [20, 20000]\n")
    with pytest.raises(SystemExit) as exc:
        _common.worker_result(_proc(1, "", err), "worker fig2a")
    assert str(exc.value) == ("worker fig2a failed (exit status 1): rhjax.errors.ParameterError: parameter "
                              "'n_compartments' = -5: must be an integer in [20, 20000]")
    with pytest.raises(SystemExit, match=r"worker failed \(killed by signal 9\): nothing on stderr"):
        _common.worker_result(_proc(-9), "worker")
    with pytest.raises(SystemExit, match=r"worker failed \(exit status 0\): no RESULT line"):
        _common.worker_result(_proc(0, "some output\n"), "worker")


def test_a_worker_must_have_run_the_checkout_it_was_given(tmp_path):
    root = _fake_checkout(tmp_path / "prev")
    mine = {"rhjax_file": str(root / "rhjax" / "__init__.py"), "rhjax_outside": [], "x": 1}
    assert _common.worker_result(_proc(0, "log\nRESULT " + json.dumps(mine)), "w", root=str(root)) == mine
    cases = {"not from the checkout": dict(mine, rhjax_file=str(ROOT / "rhjax" / "__init__.py")),
             "from outside the checkout": dict(mine, rhjax_outside=[f"rhjax.errors ({ROOT}/rhjax/errors.py)"]),
             "did not report which rhjax": {"x": 1}}
    for message, result in cases.items():
        with pytest.raises(SystemExit, match=message):
            _common.worker_result(_proc(0, "RESULT " + json.dumps(result)), "w", root=str(root))
    origin = _common.rhjax_origin()  # this process: every rhjax module from this checkout
    assert Path(origin["rhjax_file"]).resolve().is_relative_to(ROOT) and origin["rhjax_outside"] == []


def test_a_previous_checkout_without_rhjax_is_not_timed_as_this_one(tmp_path):
    """An existing folder with an empty rhjax package: the worker (which would get every module from this
    checkout's editable install) is refused before it runs anything, and no comparison is written."""
    prev = _fake_checkout(tmp_path / "prev")
    p = _script("rop_fast.py", "--scaling", "20", "--previous", prev, "--out", tmp_path / "out")
    assert p.returncode == 1, p.stdout[-2000:] + p.stderr[-2000:]
    assert p.stderr.strip().splitlines()[-1].startswith("previous-main worker "), p.stderr
    assert not (tmp_path / "out" / "rop_scaling.json").exists()


def test_results_are_written_atomically(tmp_path):
    path = tmp_path / "r.json"
    _common.write_json(path, {"a": 1, "nan": float("nan")})
    assert json.loads(path.read_text()) == {"a": 1, "nan": None}  # strict JSON
    with pytest.raises(UnicodeEncodeError):  # a write that fails half-way leaves the previous file
        _common.write_text(path, "partial \ud800")
    assert json.loads(path.read_text())["a"] == 1 and os.listdir(tmp_path) == ["r.json"]
    written = _common.Results("t", quick=True, out=tmp_path / "o").write()
    assert written == tmp_path / "o" / "t_quick.json" and os.listdir(tmp_path / "o") == ["t_quick.json"]
    assert json.loads(written.read_text())["machine"]["cpu_count"] >= 1


def test_scripts_write_only_through_the_atomic_helpers_and_check_their_checkouts():
    for path in sorted(BENCH.glob("*.py")):
        if path.name == "_common.py":
            continue
        code = path.read_text()
        for direct in (".write_text(", "os.replace(", "fig.savefig("):
            assert direct not in code, f"{path.name}: {direct} (write through _common.write_json/write_text)"
        if "PYTHONPATH=" in code.replace("`PYTHONPATH=", ""):  # runs another checkout in a worker
            assert "checkout(ap" in code and re.search(r"worker_result\(.*root=", code), \
                f"{path.name}: check the checkout (`_common.checkout`) and what its worker imported (`worker_result`)"


def test_hard_cases_only_is_a_subset_with_its_own_files(tmp_path):
    assert [c.name for c in hard_cases.select_cases("rop/dt=1.01", True)] == ["rop/dt=1.01 limit"]
    assert "shell/h=0.7" in [c.name for c in hard_cases.select_cases("shell/h=", False)]
    with pytest.raises(ValueError, match=r"matches no case.*shell/E_ratio=0\.05"):
        hard_cases.select_cases("zzz", False)
    assert hard_cases.results_stem(False) == "hard_cases" and hard_cases.results_stem(True) == "hard_cases_quick"
    assert hard_cases.results_stem(True, "rop/") == "hard_cases_quick_only"
    hard_cases.main(["--quick", "--only", "rop/dt=1.01", "--out", str(tmp_path)])  # refused before stepping: ~2 s
    assert sorted(os.listdir(tmp_path)) == ["hard_cases_quick_only.json", "hard_cases_quick_only.md"]
    d = json.loads((tmp_path / "hard_cases_quick_only.json").read_text())
    assert d["complete"] is False and d["only"] == "rop/dt=1.01" and len(d["cases"]) == 1
    assert d["cases_total"] == len(hard_cases.select_cases("", True)) and d["machine"]["cpu_count"] >= 1
