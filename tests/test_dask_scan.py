"""Scans on a 2-worker Dask `LocalCluster`: same numbers as one process, a killed worker's batch is re-run,
and a killed client resumes computing only the missing points."""

import functools
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

distributed = pytest.importorskip("distributed", reason="Dask scans need the optional extra rhjax[cluster]")
import cloudpickle  # noqa: E402  (a dependency of distributed)

from rhjax.distributed import ClusterError, cluster_client  # noqa: E402
from rhjax.scan import run_scan  # noqa: E402

# The workers cannot import this test module: send its point functions by value.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

AXES = {"x": np.linspace(0.0, 1.0, 6), "y": np.linspace(1.0, 2.0, 4)}


def _toy(p):
    return {"f": jnp.sin(p["x"]) * p["y"] ** 2 + jnp.exp(-p["x"] * p["y"]), "g": p["x"] + p["y"]}


def _logged(p, log, die_at=None, marker=None):
    """`_toy`, appending each computed point to `log`; the worker process dies the first time it reaches
    the point x == `die_at` (the `marker` file remembers it died once)."""
    def record(x, y):
        if die_at is not None and x == die_at and not os.path.exists(marker):
            open(marker, "w").close()
            os._exit(1)
        with open(log, "a") as fh:
            fh.write(json.dumps([float(x), float(y)]) + "\n")
        time.sleep(0.02)  # a batch takes a moment, so a client can be killed between batches
        return np.float64(0)

    z = jax.pure_callback(record, jax.ShapeDtypeStruct((), jnp.float64), p["x"], p["y"], vmap_method="sequential")
    out = _toy(p)
    return {"f": out["f"] + z, "g": out["g"]}


def _points(log):
    return [tuple(json.loads(line)) for line in log.read_text().splitlines()]


@pytest.fixture(scope="module")
def client():
    with cluster_client(workers=2) as c:
        yield c


def test_two_worker_scan_equals_the_single_process_scan(client, tmp_path):
    local = run_scan("toy", _toy, AXES, tmp_path / "local.h5", batch_size=4, progress=False)
    dask = run_scan("toy", _toy, AXES, tmp_path / "dask.h5", batch_size=4, progress=False, client=client)
    assert dask["done"].all()
    for k in ("f", "g"):
        np.testing.assert_allclose(dask[k], local[k], rtol=0, atol=1e-10)
    with h5py.File(tmp_path / "dask.h5") as f, h5py.File(tmp_path / "local.h5") as g:
        assert f.attrs["signature"] == g.attrs["signature"]  # the same file: a scan may resume on either
        np.testing.assert_allclose(f["results/f"][()], g["results/f"][()], rtol=0, atol=1e-10)


def test_a_killed_worker_s_batch_is_rerun_and_nothing_is_lost(client, tmp_path):
    log, marker = tmp_path / "log.jsonl", tmp_path / "died"
    die_at = float(AXES["x"][3])
    fn = functools.partial(_logged, log=str(log), die_at=die_at, marker=str(marker))
    out = run_scan("toy", fn, AXES, tmp_path / "s.h5", batch_size=4, progress=False, client=client)
    assert marker.exists(), "no worker was killed"
    assert out["done"].all()
    X, Y = np.meshgrid(AXES["x"], AXES["y"], indexing="ij")
    np.testing.assert_allclose(out["f"], np.sin(X) * Y ** 2 + np.exp(-X * Y), rtol=0, atol=1e-10)
    computed = _points(log)
    assert set(computed) == {(x, y) for x in AXES["x"] for y in AXES["y"]}
    # Recomputed: the killed batch (x == die_at, batch_size 4), and any batch the dead worker had finished
    # but the client not yet gathered (Dask keeps results on the worker that made them); whole batches only.
    twice = {pt for pt in computed if computed.count(pt) > 1}
    assert max(map(computed.count, computed)) <= 2
    assert (die_at, AXES["y"][0]) not in twice  # it died before logging its first point, then ran once
    for x in {x for x, _ in twice}:
        assert {(x, y) for y in AXES["y"]} <= twice


_CLIENT = textwrap.dedent("""
    import functools, sys
    import cloudpickle
    import test_dask_scan as t
    from rhjax.distributed import cluster_client
    from rhjax.scan import run_scan
    cloudpickle.register_pickle_by_value(t)
    log, out = sys.argv[1], sys.argv[2]
    with cluster_client(workers=2) as client:
        run_scan("toy", functools.partial(t._logged, log=log), t.AXES, out, batch_size=2, progress=False,
                 client=client)
""")


def test_a_killed_client_resumes_computing_only_the_missing_points(client, tmp_path):
    log, out = tmp_path / "log.jsonl", tmp_path / "s.h5"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(__file__), os.environ.get("PYTHONPATH", "")]))
    # Its own process group, so the client and its local cluster's workers die together.
    proc = subprocess.Popen([sys.executable, "-c", _CLIENT, str(log), str(out)], env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    done_before = None
    try:
        deadline = time.monotonic() + 50
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with h5py.File(out) as f:
                    done_before = f["done"][()].copy()
            except (OSError, KeyError):
                done_before = None
            if done_before is not None and done_before.sum() >= 4:
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        stderr = proc.communicate()[1].decode()
    assert done_before is not None and 4 <= done_before.sum() < done_before.size, stderr[-2000:]
    with h5py.File(out) as f:  # the file as the client left it
        done_before = f["done"][()]
    n_first = len(_points(log))
    resumed = run_scan("toy", functools.partial(_logged, log=str(log)), AXES, out, batch_size=2, progress=False,
                       client=client)
    assert resumed["done"].all()
    np.testing.assert_allclose(resumed["g"], np.add.outer(AXES["x"], AXES["y"]), rtol=0, atol=1e-12)
    finished = {(float(AXES["x"][i]), float(AXES["y"][j])) for i, j in zip(*np.nonzero(done_before))}
    second = _points(log)[n_first:]
    assert not finished & set(second), "finished points were recomputed"
    assert len(second) == len(set(second)) == done_before.size - done_before.sum()


def _fails_once(p, marker):
    """`_toy`, raising (not dying) the first time it runs anywhere."""
    def check(x):
        if not os.path.exists(marker):
            open(marker, "w").close()
            raise RuntimeError("transient failure")
        return np.float64(0)

    return {"f": _toy(p)["f"] + jax.pure_callback(check, jax.ShapeDtypeStruct((), jnp.float64), p["x"],
                                                  vmap_method="sequential")}


def test_a_batch_that_raised_is_retried_and_one_that_keeps_raising_stops_the_scan(client, tmp_path):
    fn = functools.partial(_fails_once, marker=str(tmp_path / "failed"))
    out = run_scan("toy", fn, AXES, tmp_path / "s.h5", batch_size=8, progress=False, client=client, retries=1)
    assert out["done"].all()
    (tmp_path / "failed").unlink()
    with pytest.raises(RuntimeError, match="transient failure"):
        run_scan("toy", fn, AXES, tmp_path / "t.h5", batch_size=8, progress=False, client=client, retries=0)


def _threads_seen():
    return {"mkl": os.environ.get("MKL_NUM_THREADS"), "xla": os.environ.get("XLA_FLAGS", ""),
            "cores": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None}


def test_each_local_worker_gets_its_own_share_of_the_cores(client):
    """N workers on C cores: each may use ⌊C/N⌋ compute threads (MKL, and XLA: single-threaded Eigen for one)
    and is pinned to its own cores (one core included: two unpinned single-threaded workers shared cores with
    each other and the client), so the workers do not oversubscribe the machine."""
    from rhjax.distributed import core_shares

    shares = core_shares(2)
    share = len(shares[0])
    seen = client.run(_threads_seen)
    assert len(seen) == 2
    for s in seen.values():
        assert s["mkl"] == str(share)
        assert ("--xla_cpu_multi_thread_eigen=false" in s["xla"]) == (share == 1)
        if s["cores"] is not None:
            assert len(s["cores"]) == share
    if all(s["cores"] is not None for s in seen.values()):
        assert sorted(s["cores"] for s in seen.values()) == sorted(shares)


def _config_seen(keys):
    import dask

    return {k: dask.config.get(k) for k in keys}


def test_a_local_cluster_runs_with_dask_s_background_work_slowed_down(client):
    """The workers (a new process each: configured by environment) and this process's scheduler see
    `LOCAL_CLUSTER_CONFIG` (the profiler off, the monitors' intervals long), so Dask's wake-ups do not take the
    cores from the tasks."""
    from rhjax.distributed import LOCAL_CLUSTER_CONFIG, config_environment

    keys = list(LOCAL_CLUSTER_CONFIG)
    seen = client.run(_config_seen, keys)
    assert len(seen) == 2
    for s in seen.values():
        assert s == LOCAL_CLUSTER_CONFIG
    assert _config_seen(keys) == LOCAL_CLUSTER_CONFIG  # the scheduler runs in this process
    assert config_environment({"distributed.admin.system-monitor.interval": "5s"}) == {
        "DASK_DISTRIBUTED__ADMIN__SYSTEM_MONITOR__INTERVAL": "5s"}


def test_the_user_s_dask_configuration_is_restored_after_a_local_cluster():
    import dask

    key = "distributed.worker.profile.enabled"
    before = dask.config.get(key)
    with cluster_client(workers=1):
        assert dask.config.get(key) is False
    assert dask.config.get(key) == before


def test_core_shares_are_disjoint_and_equal():
    from rhjax.distributed import core_shares, worker_environment

    assert core_shares(2, list(range(8))) == [[0, 1, 2, 3], [4, 5, 6, 7]]
    assert core_shares(3, [2, 3, 5, 7, 11, 13, 17]) == [[2, 3], [5, 7], [11, 13]]
    assert core_shares(3, [0, 1]) == [[0], [1], [0]]  # more workers than cores: one each, in turn
    assert worker_environment(4) == {"OMP_NUM_THREADS": "4", "MKL_NUM_THREADS": "4", "OPENBLAS_NUM_THREADS": "4"}


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux-only")
def test_the_pinning_plugin_narrows_every_thread_of_its_worker():
    code = textwrap.dedent("""
        import os, threading, types
        from rhjax.distributed import _PinCores
        first = sorted(os.sched_getaffinity(0))[0]
        seen = []
        started, stop = threading.Event(), threading.Event()
        def other():  # a thread that exists before the plugin runs, as the worker's event loop does
            started.set(); stop.wait(); seen.append(sorted(os.sched_getaffinity(0)))
        t = threading.Thread(target=other); t.start(); started.wait()
        _PinCores([[first]]).setup(types.SimpleNamespace(name=0))
        _PinCores([[first]]).setup(types.SimpleNamespace(name="remote-worker"))  # not a local worker: no-op
        stop.set(); t.join()
        print(sorted(os.sched_getaffinity(0)) == [first] and seen == [[first]])
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "True", out.stderr


def test_a_bad_scheduler_address_is_a_named_error():
    with pytest.raises(ClusterError, match="no Dask scheduler at 'tcp://127.0.0.1:9'"):
        with cluster_client(scheduler="tcp://127.0.0.1:9", timeout=2):
            pass


def test_cli_scan_on_a_bad_scheduler_exits_2_naming_it(capsys):
    from rhjax.cli import main

    rc = main(["scan", "--e-ratio", "0.5:1:2", "--p-ratio", "1:2:2", "--out", "unused.h5", "--no-progress",
               "--scheduler", "tcp://127.0.0.1:9"])
    assert rc == 2
    assert "no Dask scheduler at 'tcp://127.0.0.1:9'" in capsys.readouterr().err


@pytest.fixture
def not_a_scheduler():
    """`serve(mode)`: the tcp:// address of a server in a thread that accepts connections and either stays silent
    or answers in HTTP (`mode` "silent" or "http"), closing each connection after 8 s (so that a client without a
    deadline on Dask's handshake fails, late, instead of hanging the test run)."""
    import socket
    import threading

    stop, listeners = threading.Event(), []

    def serve(mode):
        listener = socket.create_server(("127.0.0.1", 0))
        listener.settimeout(0.2)
        listeners.append(listener)

        def hold(conn):
            with conn:
                if mode == "http":
                    conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n" * 4)
                stop.wait(8.0)

        def accept():
            while not stop.is_set():
                try:
                    conn, _ = listener.accept()
                except OSError:  # the 0.2 s timeout (to look at `stop`), or the listener closed
                    continue
                threading.Thread(target=hold, args=(conn,), daemon=True).start()

        threading.Thread(target=accept, daemon=True).start()
        return f"tcp://127.0.0.1:{listener.getsockname()[1]}"

    yield serve
    stop.set()
    for listener in listeners:
        listener.close()


def test_a_server_that_never_answers_is_a_named_error_within_the_timeout(not_a_scheduler):
    """Dask's timeout bounds the TCP connect only: a server that accepts and stays silent hung the client for
    good (here: until the server closes, 8 s)."""
    address = not_a_scheduler("silent")
    tic = time.monotonic()
    with pytest.raises(ClusterError, match=f"no Dask scheduler at '{address}'.*no Dask handshake within 2 s"):
        with cluster_client(scheduler=address, timeout=1):
            pass
    assert time.monotonic() - tic < 6


def test_a_server_answering_another_protocol_is_a_named_error(not_a_scheduler):
    """An HTTP answer's first bytes once read as a Dask frame length: an exabyte allocation's MemoryError."""
    address = not_a_scheduler("http")
    with pytest.raises(ClusterError, match=f"no Dask scheduler at '{address}'.*not in Dask's protocol"):
        with cluster_client(scheduler=address, timeout=5):
            pass


def test_cli_scan_on_a_server_that_is_no_scheduler_or_another_scheme_exits_2(not_a_scheduler, capsys):
    from rhjax.cli import main

    args = ["scan", "--e-ratio", "0.5:1:2", "--p-ratio", "1:2:2", "--out", "unused.h5", "--no-progress", "--scheduler"]
    address = not_a_scheduler("http")
    assert main([*args, address]) == 2
    assert f"no Dask scheduler at '{address}'" in capsys.readouterr().err
    assert main([*args, "ucx://127.0.0.1:8786"]) == 2  # was a TypeError from Dask's UCX connector
    assert "'scheduler' = 'ucx://127.0.0.1:8786'" in capsys.readouterr().err


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"scheduler": "ucx://127.0.0.1:8786"}, r"'ucx://127.0.0.1:8786'.*schemes supported: tcp://.*not ucx://"),
    ({"scheduler": "tls://127.0.0.1:8786"}, r"'tls://127.0.0.1:8786'.*schemes supported: tcp://.*not tls://"),
    ({"scheduler": 8786}, r"parameter 'scheduler' = 8786: must be .*tcp://HOST:PORT"),
    ({"scheduler": "tcp://127.0.0.1"}, r"'scheduler' = 'tcp://127.0.0.1'.*PORT in \[1, 65535\]"),
    ({"scheduler": "127.0.0.1:99999"}, r"PORT in \[1, 65535\]"),
    ({"scheduler": "tcp://127.0.0.1:9", "timeout": float("nan")}, r"parameter 'timeout' = nan: must be finite"),
    ({"scheduler": "tcp://127.0.0.1:9", "timeout": "x"}, r"parameter 'timeout' = 'x': .*\(0, inf\)"),
    ({"scheduler": "tcp://127.0.0.1:9", "timeout": -1}, r"parameter 'timeout' = -1: must be in \(0, inf\)"),
    ({"scheduler": "tcp://127.0.0.1:9", "timeout": 0}, r"parameter 'timeout' = 0: must be in \(0, inf\)"),
    ({"workers": 0}, r"parameter 'workers' = 0: must be an integer in \[1, 1024\]"),
    ({"workers": 2.0}, r"parameter 'workers' = 2.0: must be an integer in \[1, 1024\]"),
])
def test_bad_cluster_arguments_are_refused_by_name_before_connecting(kwargs, match):
    """ucx:// and tls:// raised Dask's TypeError, an int scheduler TypeError, a NaN or text timeout KeyError,
    and -1 a ClusterError blaming the address."""
    from rhjax.errors import ParameterError

    with pytest.raises(ParameterError, match=match):
        with cluster_client(**kwargs):
            pass


def test_a_running_scheduler_is_reached_by_its_address(client):
    """The handshake checked first does not stand in the way of a real scheduler (here the local cluster's)."""
    address = client.scheduler.address
    assert address.startswith("tcp://")
    with cluster_client(scheduler=address, timeout=10) as remote:
        assert len(remote.nthreads()) == 2
        assert remote.submit(sum, [1, 2, 3]).result(timeout=30) == 6


def test_the_wall_model_survives_the_trip_to_a_worker():
    """What a worker receives: a pickled wall model whose geometry morph still builds the reference geometry
    (a kept PyTreeDef of an equinox Module once unpickled as '_Missing' and failed every batch on the workers)."""
    from rhjax.wall import wall_model

    model = wall_model(h=4.0)
    back = cloudpickle.loads(cloudpickle.dumps(model))
    geom = back.system_for(back.params()).geom
    assert jax.tree_util.tree_structure(geom) == jax.tree_util.tree_structure(model.system.geom)
    for a, b in zip(jax.tree_util.tree_leaves(geom), jax.tree_util.tree_leaves(model.system.geom), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)


@pytest.mark.slow
def test_two_worker_scan_of_the_wall_equals_the_single_process_scan(client, tmp_path):
    from rhjax.wall import shell_point_fn, wall_model

    model = wall_model(h=4.0)
    axes = {"E_ratio": np.linspace(0.5, 1.0, 4), "P_ratio": np.array([1.0, 2.0])}
    point = shell_point_fn(model, model.params())
    local = run_scan("wall", point, axes, tmp_path / "local.h5", batch_size=4, progress=False)
    dask = run_scan("wall", point, axes, tmp_path / "dask.h5", batch_size=4, progress=False, client=client)
    assert dask["done"].all() and dask["converged"].all()
    np.testing.assert_allclose(dask["alignment"], local["alignment"], rtol=0, atol=1e-10)


def test_core_shares_of_no_workers_is_a_named_error():
    from rhjax.distributed import core_shares
    from rhjax.errors import ParameterError

    with pytest.raises(ParameterError, match=r"parameter 'workers' = 0: must be an integer in \[1, inf\)"):
        core_shares(0, [0, 1])  # a ZeroDivisionError before (found by probing)
    assert core_shares(2, [0, 1]) == [[0], [1]]
