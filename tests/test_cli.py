"""The command line: scenes listing, run contract (HDF5 + PNG + JSON), clean errors."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import pytest

RHJAX = [sys.executable, "-m", "rhjax.cli"]


def _umask():
    import os

    mask = os.umask(0)
    os.umask(mask)
    return mask


def _run(*args, cwd=None):
    return subprocess.run([*RHJAX, *args], capture_output=True, text=True, cwd=cwd)


def test_help_lists_commands():
    proc = _run("--help")
    assert proc.returncode == 0
    for word in ("scenes", "run", "examples"):
        assert word in proc.stdout


def test_scenes_one_line_each():
    proc = _run("scenes")
    lines = proc.stdout.strip().splitlines()
    assert proc.returncode == 0
    assert any(line.startswith("fig2a ") for line in lines)
    assert all(len(line.split()) > 2 for line in lines)


def test_run_writes_self_describing_h5_png_and_json(tmp_path):
    out = tmp_path / "sub" / "b.h5"
    proc = _run("run", "fig2b", "--set", "t_max=5", "--set", "k2=0.02", "--json", "--out", str(out))
    # t_max = 5 s stops the run before its steady state: the files are written, the exit status says so
    assert proc.returncode == 1, proc.stderr
    assert "rhjax: error: fig2b did not converge: no steady state by t_max = 5 s" in proc.stderr
    assert "Traceback" not in proc.stderr
    metrics = json.loads(proc.stdout)
    for key in ("rop_peaks", "rop_peak_axial", "rop_peak_lateral", "auxin_gradient", "t_equilibrium", "residual"):
        assert key in metrics
    assert metrics["converged"] == 0.0
    assert oct(out.stat().st_mode & 0o777) == oct(0o666 & ~_umask())
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with h5py.File(out) as f:
        assert f.attrs["scene"] == "fig2b" and "rhjax_version" in f.attrs and "created" in f.attrs
        assert f["params"].attrs["k2"] == 0.02
        assert "k2" in json.loads(f["params"].attrs["_units"])
        for path in ("mesh/centroids", "mesh/area", "mesh/boundary", "mesh/poly_offsets", "rop/Ra", "rop/Ri",
                     "rop/auxin", "metrics/rop_peaks"):
            assert path in f, path
        assert f["mesh/centroids"].shape == (286, 2)


@pytest.mark.parametrize(
    "args, message",
    [
        (("run", "fig9"), "unknown scene 'fig9'"),
        (("run", "fig2a", "--set", "k9=1"), "unknown parameter 'k9'"),
        (("run", "fig2a", "--set", "k2=-3"), "parameter 'k2' = -3: must be in [0, 1e+06]"),
        (("run", "fig2a", "--set", "k2"), "--set expects NAME=VALUE"),
    ],
)
def test_bad_input_exits_nonzero_without_traceback(args, message):
    proc = _run(*args)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


def test_public_api_is_lazy_complete_and_what_the_readme_uses():
    """`import rhjax` loads no model and no matplotlib; every name of `rhjax.__all__` resolves; the README's
    Python examples use only names of `rhjax.__all__`."""
    import ast
    import re
    from pathlib import Path

    script = ("import sys, rhjax; loaded = sorted(m for m in sys.modules if m.startswith(('rhjax.', 'matplotlib')));"
              "print(loaded); [getattr(rhjax, n) for n in rhjax.__all__]; print('resolved', len(rhjax.__all__))")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    loaded, resolved = proc.stdout.strip().splitlines()
    assert loaded == "['rhjax._version', 'rhjax.cache', 'rhjax.errors']", loaded
    import rhjax

    assert resolved == f"resolved {len(rhjax.__all__)}"

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, re.S)
    assert blocks
    for block in blocks:
        for node in ast.walk(ast.parse(block)):
            if isinstance(node, ast.ImportFrom):
                assert node.module == "rhjax", ast.unparse(node)
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "rhjax":
                assert node.attr in rhjax.__all__, node.attr


def test_compile_cache_is_on_at_import_and_reused_by_a_second_process(tmp_path):
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "RHJAX_NO_CACHE")}
    env.update(XDG_CACHE_HOME=str(tmp_path), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    script = ("import rhjax, jax, jax.numpy as jnp; hits = []\n"
              "jax.monitoring.register_event_listener("
              "lambda e, **k: hits.append(e) if e == '/jax/compilation_cache/cache_hits' else None)\n"
              "jax.jit(lambda x: jnp.sin(x) * 3.0)(jnp.ones(7)).block_until_ready()\n"
              "print(jax.config.jax_compilation_cache_dir, len(hits))")
    runs = [subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env) for _ in range(2)]
    assert all(r.returncode == 0 for r in runs), runs[-1].stderr[-2000:]
    (where, first), (_, second) = (r.stdout.split() for r in runs)
    assert where == str(tmp_path / "rhjax" / "jax") and any((tmp_path / "rhjax" / "jax").iterdir())
    assert int(first) == 0 and int(second) >= 1  # the second process loads what the first compiled


def test_a_cache_folder_that_cannot_be_made_turns_the_cache_off_once(tmp_path):
    """Found by probing: with a file where the cache folder goes, JAX warned at every compiled program (an
    error under `python -W error`). rhjax now says once that the cache is off, and runs."""
    import os

    (tmp_path / "rhjax").write_text("a file, not a folder")
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "RHJAX_NO_CACHE")}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    script = ("import rhjax, jax, jax.numpy as jnp\n"
              "print(jax.config.jax_compilation_cache_dir, float(jax.jit(lambda x: 2.0 * x)(jnp.ones(2)).sum()))")
    run = subprocess.run([sys.executable, "-W", "error", "-c", script], capture_output=True, text=True, env=env)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.split() == ["None", "4.0"]
    assert run.stderr.count("compile cache off: cannot use") == 1, run.stderr


def test_a_compile_cache_folder_of_the_users_choosing_keeps_every_program(tmp_path):
    """Found by probing: with `JAX_COMPILATION_CACHE_DIR` set, rhjax left JAX's 1 s floor in place, so a scene
    kept 2 of its 46 programs there. The floor is 0 in either folder unless the user sets it."""
    import os

    env = {k: v for k, v in os.environ.items()
           if k not in ("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "RHJAX_NO_CACHE")}
    env.update(JAX_COMPILATION_CACHE_DIR=str(tmp_path / "mine"), XDG_CACHE_HOME=str(tmp_path / "xdg"))
    script = ("import rhjax, jax, jax.numpy as jnp\n"
              "jax.jit(lambda x: jnp.cos(x) + 2.0)(jnp.ones(5)).block_until_ready()\n"
              "print(jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env)
    assert run.returncode == 0, run.stderr[-2000:]
    where, floor = run.stdout.split()
    assert where == str(tmp_path / "mine") and float(floor) == 0.0
    assert any((tmp_path / "mine").iterdir())  # a millisecond program is kept
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "2.5"  # the user's own floor is kept
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env)
    assert run.stdout.split()[1] == "2.5"


_CTRL_C_IN_A_CALLBACK = """
import os, signal, sys, time
import jax, jax.numpy as jnp
import rhjax.cli as cli

def host(x):  # a host callback, as the sparse solves are: Ctrl-C lands inside it
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.2)
    return x

def command(args):
    jax.jit(lambda x: jax.pure_callback(host, jax.ShapeDtypeStruct((), jnp.float64), x))(1.0).block_until_ready()
    return 0

cli._cmd_scenes = command
sys.exit(cli.main(["scenes"]))
"""


_CTRL_C_IN_THE_SPARSE_SOLVE = """
import os, signal, sys, time
import jax, jax.numpy as jnp, numpy as np
import rhjax.cli as cli
from rhjax.linalg import sparse

def host(*args):  # the sparse solve's host routine, reached through its custom call: Ctrl-C lands inside it
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.2)
    return np.zeros(4)

sparse._host_solve = host
pattern = sparse.build_pattern(np.arange(4), np.arange(4), 4)

def command(args):
    jax.jit(lambda d, b: sparse.solve(pattern, d, b, solver="superlu"))(jnp.ones(4), jnp.ones(4)).block_until_ready()
    time.sleep(1.0)  # the interruption is raised as soon as Python runs again
    return 0

cli._cmd_scenes = command
sys.exit(cli.main(["scenes"]))
"""


@pytest.mark.parametrize("script", [_CTRL_C_IN_A_CALLBACK, _CTRL_C_IN_THE_SPARSE_SOLVE], ids=["callback", "custom-call"])
def test_ctrl_c_inside_a_jax_callback_exits_130_interrupted_without_traceback(script):
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 130, proc.stderr[-2000:]
    assert "rhjax: interrupted" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]


@pytest.mark.parametrize("out, message", [
    ("fig.png", r"cannot write .*fig.png: a result is an HDF5 file, name it FILE.h5"),
    ("r.vtu", r"cannot write .*r.vtu: a result is an HDF5 file"),  # `rhjax export r.vtu` overwrote it (probing)
    (".", r"cannot write .*: is a folder, not a file"),
    ("/proc/b.h5", r"cannot write /proc/b.h5: the folder does not accept new files"),
])
def test_run_checks_its_outputs_before_running(tmp_path, out, message):
    import re

    proc = _run("run", "fig2b", "--out", out, cwd=tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert re.search("rhjax: error: " + message, proc.stderr), proc.stderr
    assert "running fig2b" not in proc.stderr  # refused before the run
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args, message", [
    (("run", "fig3b", "--set", "E_ratio=1_0"), r"parameter 'E_ratio': cannot read '1_0' as float"),
    (("threshold", "--e-ratio", "1e-4"), r"parameter 'E_ratio' = 0.0001: must be in \[0.001, 1000\]"),
    (("threshold", "--e-ratio", "0.7", "--E", "-1"), r"parameter 'E' = -1: must be in \(0, 1e\+07\]"),
    (("scan", "--e-ratio", "0.5:1:3", "--p-ratio", "1:2000:3", "--out", "s.h5"),
     r"parameter 'P_ratio' = 2000: must be in \[0.001, 1000\]"),
    (("scan", "--e-ratio", "0.5:1:3", "--p-ratio", "1:2:3", "--out", "s.h5", "--batch-size", "0"),
     r"parameter 'batch-size' = 0: must be an integer in \[1, 4096\]"),
    (("scan", "--e-ratio", "0.5:1:100000", "--p-ratio", "1:2:100000", "--out", "s.h5"),
     r"scan grid of 100000 x 100000 = 1e\+10 points: more than 1e\+07; split it"),
    (("reproduce", "--out", "/proc/out"), r"cannot write /proc/out/report.md: "),
])
def test_threshold_and_scan_options_use_the_parameter_specs(tmp_path, args, message):
    import re

    proc = _run(*args, cwd=tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert re.search("rhjax: error: " + message, proc.stderr), proc.stderr


@pytest.mark.parametrize("args, message", [
    (("threshold", "--e-ratio", "0.7", "--p0", "0"), r"parameter '--p0' = 0: must be in \[0.6, 20\]$"),
    (("threshold", "--e-ratio", "0.7", "--p0", "100"), r"parameter '--p0' = 100: must be in \[0.6, 20\]$"),
    (("threshold", "--e-ratio", "0.7", "--h", "0"), r"parameter 'h' = 0: must be in \[0.05, 5\]$"),
    (("threshold", "--e-ratio", "0.7", "--h", "7"), r"parameter 'h' = 7: must be in \[0.05, 5\]$"),
    (("scan", "--e-ratio", "1", "--p-ratio", "1", "--out", "s.h5", "--h", "0.01"),
     r"parameter 'h' = 0.01: must be in \[0.05, 5\]$"),
    (("scan", "--e-ratio", "1", "--p-ratio", "1", "--out", "s.h5", "--h", "5.5"),
     r"parameter 'h' = 5.5: must be in \[0.05, 5\]$"),
    (("run", "fig3c", "--set", "h=0"), r"parameter 'h' = 0: must be in \[0.05, 5\]$"),
    (("run", "fig3c", "--set", "h=7"), r"parameter 'h' = 7: must be in \[0.05, 5\]$"),
    (("run", "fig3c", "--set", "h=4", "--set", "size=10"), r"parameter 'h' = 4: must be in \[0.05, 2.5\]$"),
])
def test_an_option_has_one_range_in_every_message(tmp_path, args, message):
    """Found by probing: `--p0 0` was refused with [0.001, 1000] (the pressure ratio's spec) and `--p0 100` with
    [0.6, 20] (the search's bounds); `--h 0` with [0.05, 10] (the spec) and `--h 7` with (0, 5] (the mesh: at most
    a quarter of the 20 µm wall). Each option is checked once now, by the range it has, below and above it."""
    import re

    proc = _run(*args, cwd=tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and re.search("^rhjax: error: " + message, lines[0]), proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_an_option_value_may_start_with_a_minus(capsys, tmp_path):
    """Found by probing: argparse takes only `-1` and `-1.5` for negative numbers, so `--level -1e-3` (a valid
    level; `--level=-1e-3` worked) and `--p-ratio -1:3:2` ended in "expected one argument"; each value now reaches
    its option, and -1:3:2 is refused by the pressure ratio's one range (not "ratios must be > 0" below 0 and the
    spec's [0.001, 1000] above it). An option name after an option still is one."""
    import json

    from rhjax.cli import build_parser, main

    args = build_parser().parse_args(["threshold", "--e-ratio", "-.5", "--level", "-1e-3", "--p0", "-2"])
    assert (args.e_ratio, args.level, args.p0) == ("-.5", "-1e-3", "-2")
    assert main(["threshold", "--e-ratio", "0.75", "--level", "-1e-3", "--h", "5", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["level"] == -1e-3 and row["converged"] and 1.0 < row["P_star"] < 3.0
    for argv, message in (
            (["scan", "--e-ratio", "1", "--p-ratio", "-1:3:2", "--out", str(tmp_path / "s.h5")],
             "rhjax: error: parameter 'P_ratio' = -1: must be in [0.001, 1000]"),
            (["scan", "--e-ratio", "0:1:3", "--p-ratio", "1", "--out", str(tmp_path / "s.h5")],
             "rhjax: error: parameter 'E_ratio' = 0: must be in [0.001, 1000]"),
            (["threshold", "--e-ratio", "0.7", "--level", "-2"], "parameter 'level' = -2: must be in [-1, 1]"),
            (["threshold", "--e-ratio", "-1e-3"], "parameter 'E_ratio' = -0.001: must be in [0.001, 1000]")):
        assert main(argv) == 2
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit):
        build_parser().parse_args(["threshold", "--e-ratio", "0.7", "--level", "--json"])
    assert "argument --level: expected one argument" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_scan_checks_its_result_name_as_run_does(tmp_path):
    """Found by probing: `rhjax scan --out x.txt` wrote an HDF5 file named x.txt (`rhjax run` refuses it)."""
    proc = _run("scan", "--e-ratio", "1", "--p-ratio", "1", "--out", "x.txt", cwd=tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert proc.stderr.strip() == ("rhjax: error: cannot write x.txt: a result is an HDF5 file, name it FILE.h5 "
                                   "(or .hdf5)")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("earlier, writes, message", [
    # found by probing: interrupted in its first compile, it said "files written so far are complete"
    (False, False, "rhjax: interrupted (before the first batch finished: no file was written, {out} does not exist)"),
    (True, False, "rhjax: interrupted (no batch finished in this run; {out} holds the earlier runs' points: rerun "
                  "the same command to resume)"),
    (False, True, "rhjax: interrupted ({out} holds every batch finished, each whole; rerun the same command to "
                  "resume)"),
])
def test_an_interrupted_scan_says_what_it_left(monkeypatch, capsys, tmp_path, earlier, writes, message):
    """A Ctrl-C during the scan (here raised by the scan itself, where a compile or a batch would be) says what is
    true of its file: none yet, one from earlier runs, or one holding this run's batches."""
    import rhjax.scan
    from rhjax.cli import main

    out = tmp_path / "s.h5"
    if earlier:
        out.write_bytes(b"an earlier scan")

    def interrupted(*args, **kwargs):
        if writes:
            out.write_bytes(b"a batch")
        raise KeyboardInterrupt

    monkeypatch.setattr(rhjax.scan, "run_scan", interrupted)
    assert main(["scan", "--e-ratio", "0.7", "--p-ratio", "2", "--h", "5", "--out", str(out), "--no-progress"]) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == message.format(out=out)


def test_an_interrupted_run_names_what_it_wrote(monkeypatch, capsys, tmp_path):
    """A run writes its result at the end: interrupted before, it wrote nothing (an earlier file of the same name is
    not its own); interrupted between the HDF5 file and the figure, it names the one file it wrote."""
    import rhjax.scenes.run
    from rhjax.cli import main
    from rhjax.scenes.result import SceneResult

    out = tmp_path / "r.h5"
    out.write_bytes(b"an earlier result")

    def stop(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(rhjax.scenes.run, "run_scene", stop)
    assert main(["run", "fig2b", "--out", str(out)]) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == "rhjax: interrupted (no file was written)"

    def saved_then_stopped(self, path, figure=True):
        Path(path).write_bytes(b"a result")
        raise KeyboardInterrupt

    monkeypatch.setattr(rhjax.scenes.run, "run_scene", lambda *a, **k: SceneResult("fig2b", "rop", {}, {}, {}, {}, {}))
    monkeypatch.setattr(SceneResult, "save", saved_then_stopped)
    assert main(["run", "fig2b", "--out", str(out)]) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"rhjax: interrupted (written whole: {out})"


def test_threshold_over_a_range_reports_a_point_without_a_root_and_goes_on(capsys):
    """E ratio 1 has no root at level 0 (the uniform wall is already above it): reported as not converged with
    the other points, exit status 1 (it ended the command with exit 2 and lost the rest; found by probing)."""
    import json

    from rhjax.cli import main

    assert main(["threshold", "--e-ratio", "1:0.75:2", "--h", "5", "--json"]) == 1
    out = capsys.readouterr()
    rows = json.loads(out.out)
    assert [r["converged"] for r in rows] == [False, True]
    assert rows[0]["P_star"] is None and rows[1]["P_star"] == pytest.approx(1.8159524, rel=1e-6)
    assert "no threshold pressure ratio found for E_ratio 1 (1 of 2)" in out.err


def test_run_json_is_strict_json_when_a_metric_is_nan(capsys, tmp_path):
    """k2 = 0 forms no peak, so the peak position is NaN: `--json` printed `NaN`, which strict JSON parsers
    refuse (found by probing); it is null now. An empty --out is refused, not taken for the default."""
    import json

    from rhjax.cli import main

    out = tmp_path / "r.h5"
    assert main(["run", "fig2a", "--set", "k2=0", "--set", "n_compartments=24", "--json", "--no-figure",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    metrics = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    assert metrics["rop_peaks"] == 0 and metrics["rop_peak_axial"] is None
    assert main(["run", "fig2a", "--set", "n_compartments=24", "--no-figure", "--out", ""]) == 2
    assert "cannot write '': the file name is empty" in capsys.readouterr().err
    assert main(["reproduce", "--quick", "--out", ""]) == 2
    assert "cannot write into '': the folder name is empty" in capsys.readouterr().err
    assert main(["threshold", "--e-ratio", "0.7", "--p0", "50"]) == 2  # before a mesh is built
    assert "parameter '--p0' = 50: must be in [0.6, 20]" in capsys.readouterr().err


_LONG_COMPILED_RUN = textwrap.dedent("""
    import argparse, sys
    import jax, jax.numpy as jnp
    import rhjax.cli as cli

    cli.TERM_GRACE = 2.0

    def long_run(args):  # one compiled call that holds the main thread for hours
        f = jax.jit(lambda x: jax.lax.fori_loop(0, 10**11, lambda i, v: v * 1.0000001 + 1e-9, x))
        print("started", flush=True)
        f(jnp.ones(4)).block_until_ready()
        return 0

    parser = argparse.ArgumentParser()
    parser.set_defaults(func=long_run)
    cli.build_parser = lambda: parser
    sys.exit(cli.main([]))
""")


def test_sigterm_ends_a_run_held_in_a_compiled_program():
    """Python runs a signal handler only between bytecodes: a SIGTERM during one long compiled call waited for
    it (a solve without a steady state ignored `timeout`; found by probing). The watchdog ends the process
    TERM_GRACE seconds later with status 143."""
    import signal
    import time

    proc = subprocess.Popen([sys.executable, "-c", _LONG_COMPILED_RUN], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "started"
        time.sleep(0.5)
        tic = time.perf_counter()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 143
        assert time.perf_counter() - tic < 30
        assert "rhjax: terminated (SIGTERM; no file was written)" in proc.stderr.read()
    finally:
        proc.kill()
