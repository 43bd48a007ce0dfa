"""Shared helpers for the benchmark scripts: machine description, timing, results files.

Import this module *before* numpy/jax in a benchmark script: it pins `OPENBLAS_NUM_THREADS=1`
(OpenBLAS threading is pathological on the 2-vCPU machines, see research/jax-notes.md) unless the
caller set it, and enables float64 (through `import rhjax`).

- `machine()`: CPU model, cores, load average (before/after is recorded by `Results`), thread
  environment variables, library versions, date.
- `timeit(fn, repeats=, warmup=)`: first call timed separately as `first_s` (compile + one run for a
  jitted function), then `warmup` untimed calls, then `repeats` timed calls: `min_s`, `median_s`.
- `Results(name, quick, out)`: a dict-like collector written atomically (`tmp` + `os.replace`) to
  `OUT/NAME.json` (`OUT/NAME_quick.json` in quick mode) by `.write()`.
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
        path = self.path(".json")
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(_clean(dict(self)), indent=1, sort_keys=False))
        os.replace(tmp, path)
        return path


def parse_args(description: str, extra=None) -> argparse.Namespace:
    """`--quick`, `--out`, and whatever `extra(parser)` adds."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--quick", action="store_true", help="few points, short horizons (< 60 s)")
    ap.add_argument("--out", default=None, help=f"results folder (default {RESULTS_DIR})")
    if extra is not None:
        extra(ap)
    return ap.parse_args()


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
