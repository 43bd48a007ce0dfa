"""Scan throughput on a Dask `LocalCluster` (issue 15): 2 worker processes against one process, same grid.

The wall alignment (`rhjax.wall.shell_point_fn`, the `rhjax scan` point) on an E_ratio × P_ratio grid. A scan
compiles its batch program once per process (programs with host callbacks are not kept in JAX's persistent
cache), so each mode scans two grids, each with a fresh point function as a new `rhjax scan` would: a small one
(one batch per worker) and a large one; the steady throughput is (N_large − N_small) / (t_large − t_small),
compile cancelled, and the totals are reported beside it. The large scans must agree point for point.

    python benchmarks/dask_scan.py [--quick] [--out DIR]

`--quick`: h = 4, 8 and 40 points; default h = 2.5 (the `rhjax scan` default mesh), 16 and 112 points.
Writes `results/dask_scan[_quick].json`.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401  (x64, thread settings)
from _common import Results, log, parse_args

import numpy as np  # noqa: E402

from rhjax.distributed import cluster_client  # noqa: E402
from rhjax.scan import run_scan  # noqa: E402
from rhjax.wall import shell_point_fn, wall_model  # noqa: E402


def scan(model, axes, path, client, batch):
    point = shell_point_fn(model, model.params())  # a fresh function: this scan compiles, as a new CLI run does
    tic = time.perf_counter()
    out = run_scan("shell_alignment", point, axes, path, batch_size=batch, progress=False, client=client)
    return time.perf_counter() - tic, out


def main():
    args = parse_args(__doc__.splitlines()[0])
    R = Results("dask_scan", quick=args.quick, out=args.out)
    h, n_more, batch, workers = (4.0, 32, 4, 2) if args.quick else (2.5, 96, 8, 2)
    model = wall_model(h=h)
    small = {"E_ratio": np.linspace(0.55, 0.95, workers * batch), "P_ratio": np.array([1.5])}
    large = {"E_ratio": np.linspace(0.5, 1.0, (workers * batch + n_more) // 4), "P_ratio": np.linspace(1.0, 2.5, 4)}
    n1, n2 = small["E_ratio"].size, large["E_ratio"].size * 4
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, kw in [("one process", {}), (f"{workers} Dask workers", {"workers": workers})]:
            with cluster_client(**kw) if kw else contextlib.nullcontext() as client:
                t1, _ = scan(model, small, Path(tmp) / f"{label}-small.h5", client, batch)
                t2, out = scan(model, large, Path(tmp) / f"{label}-large.h5", client, batch)
            rows[label] = dict(small_points=n1, small_s=t1, large_points=n2, large_s=t2,
                               steady_points_per_s=(n2 - n1) / (t2 - t1), alignment=np.asarray(out["alignment"]))
            log(label, {k: v for k, v in rows[label].items() if k != "alignment"})
    one, many = rows["one process"], rows[f"{workers} Dask workers"]
    R["h"], R["batch_size"], R["workers"], R["n_free"] = h, batch, workers, int(model.system.n_free)
    R["rows"] = {k: {kk: vv for kk, vv in v.items() if kk != "alignment"} for k, v in rows.items()}
    R["steady_throughput_ratio"] = many["steady_points_per_s"] / one["steady_points_per_s"]
    R["large_scan_time_ratio"] = one["large_s"] / many["large_s"]
    R["max_abs_alignment_diff"] = float(np.nanmax(np.abs(many["alignment"] - one["alignment"])))
    log({k: R[k] for k in ("steady_throughput_ratio", "large_scan_time_ratio", "max_abs_alignment_diff")})
    R.write()


if __name__ == "__main__":
    main()
