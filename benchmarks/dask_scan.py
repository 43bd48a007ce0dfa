"""Scan throughput on a Dask `LocalCluster` (issue 15): 2 worker processes against one process, same grid.

The wall alignment (`rhjax.wall.shell_point_fn`, the `rhjax scan` point) on an E_ratio × P_ratio grid. A scan
compiles its batch program once per process, or loads it from JAX's persistent cache (since 2026-12-18 the
wall programs are cached: the sparse solve is a custom call, not a host callback), so each mode first scans the
small grid once (`first_scan_s`: what a new `rhjax scan` pays, compile or cache load included), then scans two
grids, each with a fresh point function as a new `rhjax scan` would: a small one (one batch per worker) and a
large one; the steady throughput is (N_large − N_small) / (t_large − t_small), the per-scan fixed costs
cancelled, and the totals are reported beside it. The large scans must agree point for point.

Modes, in one run: one process (all cores); `cluster_client(workers=2)` (each worker its share of the cores,
`rhjax.distributed.core_shares`); the same 2 workers without the share (the behaviour before it: each worker's
XLA and MKL sized for the whole machine); one worker with one core's share — twice its throughput is what
2 workers on 2 cores could reach if two processes did not slow each other down, so `one process / (2 × one
core)` is how much of that one process already takes with its own threads; and two plain processes without
Dask, each pinned to its share with a worker's environment (single-threaded XLA and MKL for one core),
scanning half of each grid at the same time (started together at a file barrier before each scan): what two
processes reach on this machine without Dask (`plain_ceiling_ratio`; `dask_over_plain`, Dask's own cost).

    python benchmarks/dask_scan.py [--quick] [--h H] [--more N] [--batch B] [--out DIR]

`--quick`: h = 4, 8 and 40 points; default h = 2.5 (the `rhjax scan` default mesh), 16 and 112 points; `--h`,
`--more` (points beyond the small grid, a multiple of 4) override. Writes `results/dask_scan[_quick][_hH].json`
(the mesh in the name when `--h` is given).
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401  (x64, thread settings)
from _common import COUNT, Results, checked, log, parse_args, worker_result

import numpy as np  # noqa: E402

from rhjax.distributed import (LOCAL_CLUSTER_CONFIG, cluster_client, config_environment, core_shares,  # noqa: E402
                               worker_environment)
from rhjax.scan import run_scan  # noqa: E402
from rhjax.scenes.registry import wall_h_spec  # noqa: E402
from rhjax.wall import shell_point_fn, wall_model  # noqa: E402


def scan(model, axes, path, client, batch):
    # a fresh point function (a pytree since 2026-12-25: in a process or worker that ran one before it compiles
    # nothing; each mode's first scan pays the compile, and the steady throughput subtracts the small scan)
    point = shell_point_fn(model, model.params())
    tic = time.perf_counter()
    out = run_scan("shell_alignment", point, axes, path, batch_size=batch, progress=False, client=client)
    return time.perf_counter() - tic, out


@contextlib.contextmanager
def local_cluster(workers, env, config=None):
    """A plain `LocalCluster` client (single-threaded workers, `env` for their processes, the Dask `config` in
    this process and theirs): the two reference modes that `cluster_client` does not make."""
    import dask
    import distributed

    config = config or {}
    env = {**(env or {}), **config_environment(config)} or None
    with dask.config.set(config), distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                                  env=env) as cluster, distributed.Client(cluster) as client:
        yield client


def _barrier(folder: Path, phase: str, rank: int, size: int, timeout: float = 600.0) -> None:
    """Wait until all `size` plain processes have reached `phase` (a file each in `folder`)."""
    (folder / f"{phase}.{rank}").touch()
    end = time.monotonic() + timeout
    while sum((folder / f"{phase}.{k}").exists() for k in range(size)) < size:
        if time.monotonic() > end:
            raise SystemExit(f"plain process {rank}: the others did not reach '{phase}'")
        time.sleep(0.002)


def plain_worker(rank: int, size: int, h: float, batch: int, grids: dict, folder: Path) -> dict:
    """One of the plain processes: its share of each grid (E_ratio split in `size` contiguous parts), scanned
    by `run_scan` without a client after the others are ready; seconds from the barrier to its own end."""
    model = wall_model(h=h)
    out = {}
    for phase in ("first", "small", "large"):
        g = grids["small" if phase == "first" else phase]
        mine = {"E_ratio": np.array_split(np.asarray(g["E_ratio"]), size)[rank], "P_ratio": np.asarray(g["P_ratio"])}
        _barrier(folder, phase, rank, size)
        t, res = scan(model, mine, folder / f"{phase}-{rank}.h5", None, batch)
        out[f"{phase}_s"] = t
        out[f"{phase}_alignment"] = np.asarray(res["alignment"]).tolist()
    return out


def plain_processes(size: int, h: float, batch: int, small: dict, large: dict) -> dict:
    """`size` plain processes at once, each pinned to its share of the cores with a Dask worker's environment;
    a phase lasts from the barrier to the slower process's end (started together, so ≈ the later end)."""
    shares = core_shares(size)
    grids = {"small": {k: np.asarray(v).tolist() for k, v in small.items()},
             "large": {k: np.asarray(v).tolist() for k, v in large.items()}}
    with tempfile.TemporaryDirectory() as tmp:
        procs = []
        for rank in range(size):
            env = dict(os.environ, **worker_environment(len(shares[rank])))
            cmd = ["taskset", "-c", ",".join(map(str, shares[rank])), sys.executable, str(Path(__file__).resolve()),
                   "--plain-worker", json.dumps(dict(rank=rank, size=size, h=h, batch=batch, grids=grids, folder=tmp))]
            procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        results = []
        for rank, p in enumerate(procs):
            stdout, stderr = p.communicate()
            results.append(worker_result(subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr),
                                         f"plain process {rank}"))
    row = {f"{ph}_s": max(r[f"{ph}_s"] for r in results) for ph in ("first", "small", "large")}
    n1, n2 = len(small["E_ratio"]) * len(small["P_ratio"]), len(large["E_ratio"]) * len(large["P_ratio"])
    row.update(first_scan_s=row.pop("first_s"), small_points=n1, large_points=n2,
               steady_points_per_s=(n2 - n1) / (row["large_s"] - row["small_s"]),
               per_process_s={ph: [r[f"{ph}_s"] for r in results] for ph in ("small", "large")})
    # the halves back on the grid (E_ratio split in contiguous parts, each (E_part, P))
    row["alignment"] = np.concatenate([np.asarray(r["large_alignment"]) for r in results], axis=0)
    return row


def main():
    if len(sys.argv) == 3 and sys.argv[1] == "--plain-worker":
        a = json.loads(sys.argv[2])
        print("RESULT " + json.dumps(plain_worker(a["rank"], a["size"], a["h"], a["batch"], a["grids"],
                                                  Path(a["folder"]))), flush=True)
        return

    def extra(ap):
        ap.add_argument("--h", default=None, help="mesh size (default 2.5; --quick: 4)")
        ap.add_argument("--more", default=None, help="points of the large grid beyond the small one, a positive "
                        "multiple of 4 (default 96; --quick: 32)")
        ap.add_argument("--batch", default=None, help="points per batch (default 8; --quick: 4)")

    def check(ap, args):  # before anything is built: a bad value must not fall back to the default silently
        args.h = checked(ap, "--h", args.h, wall_h_spec(20.0))  # the 20 µm wall's range, as the scenes'
        args.more = checked(ap, "--more", args.more, COUNT)
        args.batch = checked(ap, "--batch", args.batch, COUNT)
        if args.more is not None and args.more % 4:
            ap.error(f"parameter '--more' = {args.more}: must be a multiple of 4 (the large grid has 4 P ratios)")

    args = parse_args(__doc__.splitlines()[0], extra, check)
    name = "dask_scan" if args.h is None else f"dask_scan_h{args.h:g}"
    name += "" if args.batch is None else f"_batch{args.batch}"
    R = Results(name, quick=args.quick, out=args.out)
    h, n_more, batch, workers = (4.0, 32, 4, 2) if args.quick else (2.5, 96, 8, 2)
    h = h if args.h is None else args.h
    n_more = n_more if args.more is None else args.more
    batch = batch if args.batch is None else args.batch
    model = wall_model(h=h)
    small = {"E_ratio": np.linspace(0.55, 0.95, workers * batch), "P_ratio": np.array([1.5])}
    large = {"E_ratio": np.linspace(0.5, 1.0, (workers * batch + n_more) // 4), "P_ratio": np.linspace(1.0, 2.5, 4)}
    n1, n2 = small["E_ratio"].size, large["E_ratio"].size * 4
    share = len(core_shares(workers)[0])
    modes = [
        ("one process", contextlib.nullcontext),
        (f"{workers} Dask workers", lambda: cluster_client(workers=workers)),
        # Before the core share and LOCAL_CLUSTER_CONFIG: distributed's defaults (MKL/OpenMP 1 thread, XLA sized
        # for the whole machine, the profiler and monitors at their default rates).
        (f"{workers} Dask workers, unshared", lambda: local_cluster(workers, None)),
        (f"1 Dask worker, {share} core(s)",
         lambda: local_cluster(1, worker_environment(share), LOCAL_CLUSTER_CONFIG)),
    ]
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, make_client in modes:
            with make_client() as client:
                t0, _ = scan(model, small, Path(tmp) / f"{label}-first.h5", client, batch)
                t1, _ = scan(model, small, Path(tmp) / f"{label}-small.h5", client, batch)
                t2, out = scan(model, large, Path(tmp) / f"{label}-large.h5", client, batch)
            rows[label] = dict(first_scan_s=t0, small_points=n1, small_s=t1, large_points=n2, large_s=t2,
                               steady_points_per_s=(n2 - n1) / (t2 - t1), alignment=np.asarray(out["alignment"]))
            log(label, {k: v for k, v in rows[label].items() if k != "alignment"})
    plain = f"{workers} plain processes, {share} core(s) each (no Dask)"
    rows[plain] = plain_processes(workers, h, batch, small, large)
    log(plain, {k: v for k, v in rows[plain].items() if k != "alignment"})
    one, many = rows["one process"], rows[f"{workers} Dask workers"]
    unshared, single = rows[f"{workers} Dask workers, unshared"], rows[f"1 Dask worker, {share} core(s)"]
    R["h"], R["batch_size"], R["workers"], R["n_free"] = h, batch, workers, int(model.system.n_free)
    R["cores_per_worker"] = share
    R["rows"] = {k: {kk: vv for kk, vv in v.items() if kk != "alignment"} for k, v in rows.items()}
    R["steady_throughput_ratio"] = many["steady_points_per_s"] / one["steady_points_per_s"]
    R["unshared_steady_throughput_ratio"] = unshared["steady_points_per_s"] / one["steady_points_per_s"]
    R["ceiling_ratio"] = workers * single["steady_points_per_s"] / one["steady_points_per_s"]
    R["worker_efficiency"] = many["steady_points_per_s"] / (workers * single["steady_points_per_s"])
    R["plain_ceiling_ratio"] = rows[plain]["steady_points_per_s"] / one["steady_points_per_s"]
    R["dask_over_plain"] = many["steady_points_per_s"] / rows[plain]["steady_points_per_s"]
    R["large_scan_time_ratio"] = one["large_s"] / many["large_s"]
    R["max_abs_alignment_diff"] = float(max(np.nanmax(np.abs(r["alignment"] - one["alignment"])) for r in rows.values()))
    log({k: R[k] for k in ("steady_throughput_ratio", "unshared_steady_throughput_ratio", "ceiling_ratio",
                           "plain_ceiling_ratio", "dask_over_plain", "worker_efficiency", "large_scan_time_ratio",
                           "max_abs_alignment_diff")})
    R.write()


if __name__ == "__main__":
    main()
