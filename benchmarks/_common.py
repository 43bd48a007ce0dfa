"""Shared helpers for the benchmark scripts: machine description, timing, results files.

Import this module *before* numpy/jax in a benchmark script: it pins `OPENBLAS_NUM_THREADS=1`
(OpenBLAS threading is pathological on the 2-vCPU machines, see research/jax-notes.md) unless the
caller set it, and enables float64 (through `import rhjax`).

- `machine()`: CPU model, cores, load average (before/after is recorded by `Results`), thread
  environment variables, library versions, date.
- `timeit(fn, repeats=, warmup=)`: first call timed separately as `first_s` (compile + one run for a
  jitted function), then `warmup` untimed calls, then `repeats` timed calls: `min_s`, `median_s`.
- `Results(name, quick, out)`: a dict-like collector written atomically to `OUT/NAME.json`
  (`OUT/NAME_quick.json` in quick mode) by `.write()`; `.savefig(fig)` writes its figure the same way.
- `write_json(path, data)`, `write_text(path, text)`: every results file of the scripts, atomically
  (`rhjax.io.atomic_path`: a temporary in the same folder, fsynced, moved over the file).
- Options: `parse_args` (`--quick`, `--out`, a `check(parser, args)` hook), `checked` (an option's value(s)
  read and range-checked by a `rhjax.spec.ParamSpec`: `COUNT` for counts, the scenes' specs for mesh sizes),
  `checkout` (a `--previous`/`--baseline` folder must hold `rhjax/__init__.py`: PYTHONPATH silently skips a
  folder that does not exist, and the worker would import this checkout instead), `rhjax_origin` (a worker's
  report of the rhjax it imported; `exit_if_mixed` before its work) and `worker_result` (a worker process's
  `RESULT {json}` line; with `root`, its rhjax, every module of it, must come from that checkout).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import rhjax  # noqa: E402,F401  (enables float64)

# Nothing else of rhjax is imported here at import time (the helpers below import what they use): the workers that
# run another checkout import this module, and a module that checkout lacks would come from this one's editable
# install (its finder serves what the checkout's folder does not hold), mixing the two (`rhjax_origin`).

RESULTS_DIR = Path(__file__).resolve().parent / "results"
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS", "XLA_FLAGS")


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(mod: str) -> str | None:
    try:
        m = __import__(mod)
        return getattr(m, "__version__", None)
    except Exception:  # noqa: BLE001  (a missing optional peer is not an error)
        return None


def machine() -> dict:
    """What the numbers were measured on (recorded in every results file)."""
    import jax

    return {
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "loadavg": list(os.getloadavg()),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "thread_env": {k: os.environ.get(k) for k in THREAD_VARS},
        "jax_devices": [str(d) for d in jax.devices()],
        "jax_x64": bool(jax.config.jax_enable_x64),
        "versions": {m: _version(m) for m in ("jax", "jaxlib", "numpy", "scipy", "diffrax", "equinox", "numba",
                                               "rhjax")},
        "rhjax_file": rhjax.__file__,  # which checkout ran (a script run with PYTHONPATH=<checkout>)
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def block(x):
    """Wait for every jax array in `x` (a pytree) and return it."""
    import jax

    return jax.block_until_ready(x)


def timeit(fn, *, repeats: int = 5, warmup: int = 1) -> dict:
    """Time `fn()` (it should block on its result itself or return jax arrays, which are waited for).

    Returns `first_s` (the first call: for a jitted function, compile + one run), `min_s`,
    `median_s` over `repeats` calls after `warmup` further untimed calls, and the last result under
    `"value"` (not JSON; pop it before writing).
    """
    tic = time.perf_counter()
    out = block(fn())
    first = time.perf_counter() - tic
    for _ in range(warmup):
        block(fn())
    ts = []
    for _ in range(max(1, repeats)):
        tic = time.perf_counter()
        out = block(fn())
        ts.append(time.perf_counter() - tic)
    return {"first_s": first, "min_s": min(ts), "median_s": statistics.median(ts), "repeats": len(ts),
            "value": out}


class CompileTimer:
    """Context manager timing JAX's own compile events (trace, lowering, backend compile).

    `compile_s` is the length of the union of the event intervals (nested jits overlap).

    `with CompileTimer() as ct: ...` then `ct.compile_s`. Lets a run that compiles inside (e.g.
    `solve_rop`, which jits per call) be split into compile and run time without a second call.
    """

    _active: list = []
    _registered = False

    def __enter__(self):
        from jax import monitoring

        if not CompileTimer._registered:
            monitoring.register_event_duration_secs_listener(CompileTimer._listen)
            CompileTimer._registered = True
        self.compile_s = 0.0
        self.events: dict[str, float] = {}
        self._intervals: list[tuple[float, float]] = []
        CompileTimer._active.append(self)
        return self

    def __exit__(self, *exc):
        CompileTimer._active.remove(self)
        # nested jits report nested (overlapping) trace intervals: count the union of the intervals
        total, cur_lo, cur_hi = 0.0, None, None
        for lo, hi in sorted(self._intervals):
            if cur_hi is None or lo > cur_hi:
                if cur_hi is not None:
                    total += cur_hi - cur_lo
                cur_lo, cur_hi = lo, hi
            else:
                cur_hi = max(cur_hi, hi)
        if cur_hi is not None:
            total += cur_hi - cur_lo
        self.compile_s = total
        return False

    @staticmethod
    def _listen(name, duration, **kw):
        if name.startswith("/jax/core/compile/"):
            end = time.perf_counter()
            for ct in CompileTimer._active:
                ct.events[name] = ct.events.get(name, 0.0) + duration
                ct._intervals.append((end - duration, end))


def timed(fn):
    """Run `fn()` once (blocking on its jax outputs): `(value, wall_s, compile_s, run_s)`."""
    with CompileTimer() as ct:
        tic = time.perf_counter()
        out = block(fn())
        wall = time.perf_counter() - tic
    return out, wall, ct.compile_s, max(wall - ct.compile_s, 0.0)


def _clean(x):
    """JSON-safe copy: numpy scalars/arrays to Python, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if hasattr(x, "shape") and hasattr(x, "dtype"):  # jax array
        return _clean(np.asarray(x))
    return x


class Results(dict):
    """Collector for one script's results; `.write()` saves it atomically as JSON."""

    def __init__(self, name: str, *, quick: bool, out: Path | str | None = None):
        super().__init__()
        self.name = name
        self.quick = quick
        self.out = Path(out) if out is not None else RESULTS_DIR
        self.t0 = time.perf_counter()
        self["benchmark"] = name
        self["quick"] = quick
        self["machine"] = machine()

    @property
    def stem(self) -> str:
        return f"{self.name}_quick" if self.quick else self.name

    def path(self, suffix: str) -> Path:
        self.out.mkdir(parents=True, exist_ok=True)
        return self.out / f"{self.stem}{suffix}"

    def write(self) -> Path:
        self["machine"]["loadavg_end"] = list(os.getloadavg())
        self["script_wall_s"] = time.perf_counter() - self.t0
        return write_json(self.path(".json"), dict(self))

    def savefig(self, fig, suffix: str = ".png", **kw) -> Path:
        """`fig.savefig` to `OUT/STEM.png`, atomically."""
        from rhjax.io import atomic_path  # noqa: PLC0415

        path = self.path(suffix)
        with atomic_path(path) as tmp:
            fig.savefig(tmp, **kw)
        return path


def write_text(path, text: str) -> Path:
    """`text` to `path` atomically (`rhjax.io.atomic_path`): a run that fails or is interrupted leaves the
    previous file or none, never a truncated one."""
    from rhjax.io import atomic_path  # noqa: PLC0415

    path = Path(path)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)
    return path


def write_json(path, data) -> Path:
    """`data` as JSON (numpy to Python, non-finite floats to null, anything else unknown as its `str`) to `path`,
    atomically (`write_text`)."""
    return write_text(path, json.dumps(_clean(data), indent=1, sort_keys=False, default=str))


def __getattr__(name):
    # `COUNT`: the `rhjax.spec.ParamSpec` of a count option (`--batch`, `--repeats`, batch sizes), an integer ≥ 1;
    # built on first use (see the imports above)
    if name == "COUNT":
        from rhjax.spec import ParamSpec  # noqa: PLC0415

        return ParamSpec(1, "1", "a count", lo=1)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def checked(ap: argparse.ArgumentParser, option: str, text, spec, *, many: bool = False):
    """The value of `option` as typed (`text`; comma-separated values if `many`: a list) read and range-checked by
    `spec` (`ParamSpec.parse`); otherwise `ap.error` naming the option and the range (exit 2, before any work).
    `None` (the option not given) stays `None`."""
    from rhjax.errors import ParameterError  # noqa: PLC0415

    if text is None:
        return None
    parts = str(text).split(",") if many else [str(text)]
    try:
        values = [spec.parse(option, part) for part in parts]
    except ParameterError as exc:
        ap.error(str(exc))
    return values if many else values[0]


def checkout(ap: argparse.ArgumentParser, option: str, folder) -> str:
    """`folder`, a checkout of rhjax given as `option` (`--previous`, `--baseline`), as an absolute path once it
    holds `rhjax/__init__.py`; otherwise `ap.error`. Python skips a PYTHONPATH entry that does not exist, so a
    worker run with `PYTHONPATH=folder` would import this checkout's rhjax and compare it with itself. `""` (not
    given) stays `""`."""
    if not folder:
        return ""
    root = Path(folder).expanduser().resolve()
    if not (root / "rhjax" / "__init__.py").is_file():
        ap.error(f"{option} {folder}: not a checkout of rhjax (no rhjax/__init__.py there)")
    return str(root)


def check_out(ap: argparse.ArgumentParser, out, option: str = "--out") -> None:
    """`ap.error` unless results can be written into the folder `out` (created if need be), before any work."""
    from rhjax.errors import FileError  # noqa: PLC0415
    from rhjax.io import check_writable  # noqa: PLC0415

    if out is None:
        return
    try:
        check_writable(Path(out) / "results.json")
    except FileError as exc:
        ap.error(f"{option} {out}: {exc}")


def rhjax_origin() -> dict:
    """Where this process's rhjax came from, for a worker to add to its `RESULT` (call it after the work, once
    everything is imported): `rhjax_file` (`rhjax.__file__`) and `rhjax_outside`, the files of the rhjax modules
    it loaded from outside that package's folder. With `PYTHONPATH=CHECKOUT`, a module the checkout lacks is
    served by this checkout's editable install instead, silently mixing the two versions."""
    home = Path(rhjax.__file__).resolve().parent
    outside = []
    for name, mod in list(sys.modules.items()):
        f = getattr(mod, "__file__", None)
        if (name == "rhjax" or name.startswith("rhjax.")) and f and not Path(f).resolve().is_relative_to(home):
            outside.append(f"{name} ({f})")
    return {"rhjax_file": rhjax.__file__, "rhjax_outside": sorted(outside)}


def exit_if_mixed() -> None:
    """A worker's first step once its imports are done: if its rhjax is mixed already (`rhjax_origin`), print the
    `RESULT` line with only the origin (its parent's `worker_result` refuses it) and exit before any work."""
    origin = rhjax_origin()
    if origin["rhjax_outside"]:
        print("RESULT " + json.dumps(origin), flush=True)
        raise SystemExit(0)


def worker_result(proc, what: str, root=None) -> dict:
    """The JSON of the `RESULT {json}` line a worker process printed (`proc`: a finished
    `subprocess.CompletedProcess`, or anything with `returncode`, `stdout`, `stderr`).

    A worker that failed raises `SystemExit` with `what`, its exit status and its last line on stderr (the
    error's message). With `root` (the checkout the worker was to import, `checkout`), the worker's
    `rhjax_origin()` must show that its rhjax, every module of it, came from `root`: otherwise `SystemExit`
    saying what it imported instead, so that no comparison is written for code that did not run.
    """
    lines = [ln for ln in (proc.stdout or "").splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not lines:
        errs = [ln.strip() for ln in (proc.stderr or "").splitlines() if ln.strip()]
        status = (f"killed by signal {-proc.returncode}" if proc.returncode and proc.returncode < 0
                  else f"exit status {proc.returncode}")
        last = errs[-1] if errs else ("no RESULT line and nothing on stderr" if not proc.returncode else
                                      "nothing on stderr")
        raise SystemExit(f"{what} failed ({status}): {last}")
    result = json.loads(lines[-1][len("RESULT "):])
    if root is not None:
        imported = result.get("rhjax_file") if isinstance(result, dict) else None
        if imported is None or "rhjax_outside" not in result:
            raise SystemExit(f"{what}: the worker did not report which rhjax it imported (rhjax_origin)")
        if not Path(imported).resolve().is_relative_to(Path(root).resolve()):
            raise SystemExit(f"{what} imported rhjax from {imported}, not from the checkout {root}: "
                             "its numbers would not be that checkout's")
        if result["rhjax_outside"]:
            mods = result["rhjax_outside"]
            raise SystemExit(f"{what} imported {len(mods)} rhjax module(s) from outside the checkout {root} (it does "
                             f"not hold them): {', '.join(mods[:3])}{', ...' if len(mods) > 3 else ''}: its numbers "
                             "would not be that checkout's")
    return result


def parse_args(description: str, extra=None, check=None) -> argparse.Namespace:
    """`--quick`, `--out`, and whatever `extra(parser)` adds; then `check(parser, args)` (where a script reads
    and range-checks its options, `checked`/`checkout`, and calls `parser.error` on bad ones) before anything
    runs. `--out` must be a folder results can be written to."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--quick", action="store_true", help="few points, short horizons (< 60 s)")
    ap.add_argument("--out", default=None, help=f"results folder (default {RESULTS_DIR})")
    if extra is not None:
        extra(ap)
    args = ap.parse_args()
    check_out(ap, args.out)
    if check is not None:
        check(ap, args)
    return args


def log(*a):
    print(*a, flush=True)


def fmt_table(rows: list[dict], cols: list[tuple[str, str, str]]) -> str:
    """Markdown table: `cols` = (key, header, format spec)."""
    head = "| " + " | ".join(h for _, h, _ in cols) + " |"
    sep = "|" + "|".join("---" for _ in cols) + "|"
    lines = [head, sep]
    for r in rows:
        cells = []
        for k, _, f in cols:
            v = r.get(k)
            if v is None or (isinstance(v, float) and not math.isfinite(v)):
                cells.append("–")
            elif f and isinstance(v, (int, float)) and not isinstance(v, bool):
                cells.append(format(v, f))
            else:
                cells.append(str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
