"""Scans compile once, shard without changing results, and resume after a SIGKILL."""

import json
import os
import subprocess
import sys
import textwrap

import equinox as eqx
import h5py

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import count_compiles
from rhjax.errors import ParameterError
from rhjax.scan import batched, run_scan


def _toy(p):
    x, y = p["x"], p["y"]
    return {"f": jnp.sin(x) * y ** 2, "g": x + y}


def test_scan_matches_pointwise_and_compiles_once(tmp_path):
    axes = {"x": np.linspace(0, 1, 5), "y": np.linspace(1, 2, 7)}
    traces = []

    def counted(p):
        traces.append(1)
        return _toy(p)

    fn = batched(counted, shard=False)
    out = run_scan("toy", counted, axes, tmp_path / "s.h5", batch_size=4, progress=False, batch_fn=fn)
    X, Y = np.meshgrid(axes["x"], axes["y"], indexing="ij")
    np.testing.assert_allclose(out["f"], np.sin(X) * Y ** 2, rtol=1e-14)
    assert out["done"].all()
    assert len(traces) == 1, "the batch function was retraced across batches"
    # A second grid of another size reuses the same compiled batch function.
    run_scan("toy2", counted, {"x": np.linspace(0, 1, 3), "y": [1.0]}, tmp_path / "t.h5",
             batch_size=4, progress=False, batch_fn=fn)
    assert len(traces) == 1


def test_second_scan_of_the_same_point_function_compiles_nothing(tmp_path):
    """`run_scan` twice on one point function, other values (same batch size): the batch program is JAX's
    own cached one, no trace and no compile the second time."""
    run_scan("toy", _toy, {"x": np.linspace(0, 1, 5), "y": [1.0, 2.0]}, tmp_path / "a.h5", batch_size=4,
             progress=False)
    with count_compiles() as compiles:
        out = run_scan("toy", _toy, {"x": np.linspace(2, 3, 3), "y": [0.5, 1.5, 2.5]}, tmp_path / "b.h5",
                       batch_size=4, progress=False)
    assert compiles == [], compiles
    np.testing.assert_allclose(out["g"], np.add.outer(np.linspace(2, 3, 3), [0.5, 1.5, 2.5]), rtol=1e-15)


def test_resume_refuses_another_grid(tmp_path):
    run_scan("toy", _toy, {"x": [0.0, 1.0], "y": [1.0]}, tmp_path / "s.h5", progress=False)
    with pytest.raises(ParameterError, match="different scan"):
        run_scan("toy", _toy, {"x": [0.0, 2.0], "y": [1.0]}, tmp_path / "s.h5", progress=False)


def test_resume_refuses_the_same_axes_in_another_order(tmp_path):
    """The results are stored flat in the first scan's axis order: the same axes named the other way round are
    another grid (it used to be taken as the same scan and the old values reshaped wrongly)."""
    axes = {"x": [1.0, 2.0, 3.0], "y": [10.0, 20.0]}
    first = run_scan("toy", _toy, axes, tmp_path / "s.h5", progress=False)
    with pytest.raises(ParameterError, match=r"the same axes in another order: \(x, y\), this scan \(y, x\)"):
        run_scan("toy", _toy, {"y": axes["y"], "x": axes["x"]}, tmp_path / "s.h5", progress=False)
    again = run_scan("toy", _toy, axes, tmp_path / "s.h5", progress=False)  # the same order resumes as before
    np.testing.assert_array_equal(again["g"], first["g"])
    np.testing.assert_allclose(again["g"], np.add.outer(axes["x"], axes["y"]), rtol=1e-15)


def test_resume_refuses_another_scene_on_the_same_grid(tmp_path):
    run_scan("toy", _toy, {"x": [0.0, 1.0], "y": [1.0]}, tmp_path / "s.h5", progress=False)
    with pytest.raises(ParameterError, match="holds a different scan"):
        run_scan("other", _toy, {"x": [0.0, 1.0], "y": [1.0]}, tmp_path / "s.h5", progress=False)


def test_resume_refuses_a_point_function_with_other_outputs(tmp_path):
    """A resume whose point function returns other outputs kept NaN in a new output at the points done before
    and NaN in the old one at the new points, all marked done (found by probing)."""
    axes, path = {"x": [0.0, 1.0, 2.0, 3.0], "y": [1.0]}, tmp_path / "s.h5"
    calls = []

    def stops_after_one_batch(batch):
        calls.append(1)
        if len(calls) > 1:
            raise RuntimeError("interrupted")
        return jax.vmap(_toy)(batch)

    with pytest.raises(RuntimeError, match="interrupted"):
        run_scan("toy", _toy, axes, path, batch_size=2, progress=False, batch_fn=stops_after_one_batch)
    more = lambda p: {**_toy(p), "h": p["x"]}  # noqa: E731
    with pytest.raises(ParameterError, match=r"returns the outputs \['f', 'g', 'h'\], but .* holds \['f', 'g'\]"):
        run_scan("toy", more, axes, path, batch_size=2, progress=False)
    out = run_scan("toy", _toy, axes, path, batch_size=2, progress=False)  # the same function still resumes
    assert out["done"].all() and np.isfinite(out["f"]).all()
    # a finished file computes no batch: the other function's outputs are traced (it returned the old results)
    with pytest.raises(ParameterError, match=r"returns the outputs \['f', 'g', 'h'\], but .* holds \['f', 'g'\]"):
        run_scan("toy", more, axes, path, batch_size=2, progress=False)
    with count_compiles() as compiles:
        again = run_scan("toy", _toy, axes, path, batch_size=2, progress=False)
    assert compiles == [] and np.array_equal(again["f"], out["f"])


def test_resume_refuses_another_version(tmp_path):
    run_scan("toy", _toy, {"x": [0.0, 1.0], "y": [1.0]}, tmp_path / "s.h5", progress=False)
    with h5py.File(tmp_path / "s.h5", "a") as f:
        f.attrs["rhjax_version"] = "0.0.0-other"
    with pytest.raises(ParameterError, match="written by rhjax 0.0.0-other"):
        run_scan("toy", _toy, {"x": [0.0, 1.0], "y": [1.0]}, tmp_path / "s.h5", progress=False)


_KILLABLE = textwrap.dedent("""
    import os, signal, sys, json
    import numpy as np, jax, jax.numpy as jnp
    import rhjax
    from rhjax.scan import run_scan
    log, out, kill_after = sys.argv[1], sys.argv[2], int(sys.argv[3])
    calls = []
    def logged(p):
        # Record every computed point on the host; die after `kill_after` batches.
        def record(x, y):
            with open(log, "a") as fh:
                fh.write(json.dumps([float(x), float(y)]) + "\\n")
            calls.append(1)
            if kill_after and len(calls) >= kill_after * 3:
                os.kill(os.getpid(), signal.SIGKILL)
            return np.float64(0)
        z = jax.pure_callback(record, jax.ShapeDtypeStruct((), jnp.float64), p["x"], p["y"],
                              vmap_method="sequential")
        return {"f": p["x"] * 10 + p["y"] + z}
    run_scan("killable", logged, {"x": np.arange(4.0), "y": np.arange(3.0)}, out,
             batch_size=3, shard=False, progress=False)
""")


def test_sigkill_mid_scan_then_resume_loses_and_repeats_nothing(tmp_path):
    log, out = tmp_path / "log.jsonl", tmp_path / "scan.h5"
    script = tmp_path / "killable.py"
    script.write_text(_KILLABLE)
    env = dict(os.environ, JAX_ENABLE_X64="1")
    first = subprocess.run([sys.executable, str(script), str(log), str(out), "3"], env=env, capture_output=True)
    assert first.returncode == -9, first.stderr.decode()[-2000:]
    with h5py.File(out) as f:
        done_before = f["done"][()].sum()
    assert done_before == 6  # two full batches landed; the third died mid-way
    second = subprocess.run([sys.executable, str(script), str(log), str(out), "0"], env=env, capture_output=True)
    assert second.returncode == 0, second.stderr.decode()[-2000:]
    computed = [tuple(json.loads(line)) for line in log.read_text().splitlines()]
    with h5py.File(out) as f:
        assert f["done"][()].all()
        np.testing.assert_array_equal(f["results/f"][()], np.arange(4.0)[:, None] * 10 + np.arange(3.0))
    finished_first = computed[:6]
    recomputed = [pt for pt in computed[9:] if pt in finished_first]
    assert not recomputed, f"finished points were recomputed: {recomputed}"
    assert len(set(computed)) == 12


_SHARDED = textwrap.dedent("""
    import os
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    import numpy as np, jax, jax.numpy as jnp
    import rhjax
    from rhjax.scan import run_scan
    assert jax.device_count() == 4
    f = lambda p: {"f": jnp.sin(p["x"]) * jnp.exp(-p["y"])}
    axes = {"x": np.linspace(0, 3, 9), "y": np.linspace(0, 1, 5)}
    a = run_scan("s", f, axes, os.path.join(os.environ["OUTDIR"], "a.h5"), batch_size=8, shard=True, progress=False)
    b = run_scan("s", f, axes, os.path.join(os.environ["OUTDIR"], "b.h5"), batch_size=8, shard=False, progress=False)
    np.testing.assert_array_equal(a["f"], b["f"])
    # a host callback in a `cond` inside a while loop (the wall Newton's shape; under an SPMD-sharded jit
    # XLA put it on device 0 and the run hung): each device runs its own slice
    def g(p):
        def body(c):
            x, k = c
            cb = lambda v: jax.pure_callback(np.cos, jax.ShapeDtypeStruct((), v.dtype), v, vmap_method="expand_dims")
            return jax.lax.cond(k % 2 == 0, cb, jnp.sin, x), k + 1
        return {"f": jax.lax.while_loop(lambda c: c[1] < 20, body, (p["x"] * p["y"], 0))[0]}
    c = run_scan("c", g, axes, os.path.join(os.environ["OUTDIR"], "c.h5"), batch_size=8, shard=True, progress=False)
    d = run_scan("c", g, axes, os.path.join(os.environ["OUTDIR"], "d.h5"), batch_size=8, shard=False, progress=False)
    np.testing.assert_allclose(c["f"], d["f"], rtol=0, atol=0)
    print("OK", a["f"].shape, c["f"].shape)
""")


def test_sharded_scan_equals_unsharded_on_four_cpu_devices(tmp_path):
    env = dict(os.environ, OUTDIR=str(tmp_path))
    proc = subprocess.run([sys.executable, "-c", _SHARDED], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "OK (9, 5) (9, 5)" in proc.stdout


def test_resume_with_another_fixed_parameter_is_refused_naming_it(tmp_path):
    run_scan("toy", _toy, {"x": [0.0, 1.0], "y": [1.0]}, tmp_path / "s.h5", progress=False,
             attrs={"h": 2.5, "E": 100.0})
    with pytest.raises(ParameterError, match=r"s.h5 was made with E = 100.0, this scan has E = 120.0: refusing"):
        run_scan("toy", _toy, {"x": [0.0, 1.0], "y": [1.0]}, tmp_path / "s.h5", progress=False,
                 attrs={"h": 2.5, "E": 120.0})
    with pytest.raises(ParameterError, match=r"was made with turgor = None, this scan has turgor = 0.3"):
        run_scan("toy", _toy, {"x": [0.0, 1.0], "y": [1.0]}, tmp_path / "s.h5", progress=False,
                 attrs={"h": 2.5, "E": 100.0, "turgor": 0.3})
    same = run_scan("toy", _toy, {"x": [0.0, 1.0], "y": [1.0]}, tmp_path / "s.h5", progress=False,
                    attrs={"h": 2.5, "E": 100.0})
    assert same["done"].all()


def test_scan_refuses_a_file_another_live_process_writes(tmp_path):
    from rhjax.errors import FileError

    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / "s.h5.lock").write_text(f"{other.pid}\n")
        with pytest.raises(FileError, match=rf"s.h5 is being written by process {other.pid}"):
            run_scan("toy", _toy, {"x": [0.0, 1.0], "y": [1.0]}, tmp_path / "s.h5", progress=False)
        assert not (tmp_path / "s.h5").exists()
    finally:
        other.kill()
        other.wait()


def test_batch_never_much_larger_than_the_grid(tmp_path):
    shapes = []

    def point(p):
        return {"f": p["x"] * 2.0}

    def batch_fn(batch):
        shapes.append(batch["x"].shape)
        return jax.vmap(point)(batch)

    run_scan("toy", point, {"x": np.arange(3.0)}, tmp_path / "s.h5", batch_size=100_000, shard=False,
             progress=False, batch_fn=batch_fn)
    assert shapes == [(4,)]


_SHARDED_WALL = textwrap.dedent("""
    import os
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import numpy as np, jax, jax.numpy as jnp
    import rhjax
    from rhjax.scan import batched
    from rhjax.wall import shell_point_fn, wall_model
    assert jax.device_count() == 2
    from rhjax.linalg import sparse
    point = shell_point_fn(wall_model(h=4))
    pts = {"E_ratio": jnp.full(4, 0.7), "P_ratio": jnp.linspace(1.2, 2.4, 4)}
    seen, orig = [], sparse.PardisoFactorization.refactor
    if sparse.pardiso_available():  # each slice's solves get half of the (affinity's) cores, at least one
        lib = sparse._mkl_runtime()
        sparse.PardisoFactorization.refactor = lambda self, d: seen.append(int(lib.MKL_Get_Max_Threads())) or orig(self, d)
    a = batched(point)(pts)["alignment"]
    want = max(1, len(os.sched_getaffinity(0)) // 2)
    assert all(n == want for n in seen), (seen, want)
    sparse.PardisoFactorization.refactor = orig
    b = batched(point, shard=False)(pts)["alignment"]
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12)
    print("OK", len(seen), np.asarray(a).round(6).tolist())
""")


@pytest.mark.slow
def test_wall_scan_batch_split_over_two_cpu_devices():
    """The wall point function (host sparse solves in the Newton) on 2 CPU devices equals one device. Under the
    former SPMD-sharded jit XLA placed the callback on device 0 and the run hung in a collective, then aborted
    (benchmarks/wall_speed.py --batch); the timeout turns a hang into a failure."""
    proc = subprocess.run([sys.executable, "-c", _SHARDED_WALL], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "OK" in proc.stdout


@pytest.mark.slow
def test_wall_points_run_one_after_another_with_chord_steps_and_equal_the_vmap():
    """`shell_point_fn` is run by `batched` as a `lax.map` (its points' Newton keeps its chord steps and its
    control flow), a `vectorize=True` one as a vmap with plain Newton steps; both reach the same equilibria
    (the Newton tolerance), the mapped points with fewer factorised tangents than the vmap's steps."""
    import jax.numpy as jnp

    from rhjax.linalg.sparse import POOL
    from rhjax.scan import batched
    from rhjax.wall import shell_point_fn, wall_model

    model = wall_model(h=4)
    pts = {"E_ratio": jnp.full(3, 0.7), "P_ratio": jnp.array([1.3, 1.9, 2.5])}
    mapped, vectorized = shell_point_fn(model), shell_point_fn(model, vectorize=True)
    assert mapped.vectorize is False and vectorized.vectorize is True
    counts = {}
    out = {}
    for name, point in (("map", mapped), ("vmap", vectorized)):
        POOL.clear()
        f0 = POOL.counts["factorizations"]
        out[name] = jax.block_until_ready(batched(point, shard=False)(pts))  # dispatch is asynchronous: the
        counts[name] = POOL.counts["factorizations"] - f0  # host solves have all run only once the result is ready
    assert np.all(np.asarray(out["map"]["converged"]) == 1) and np.all(np.asarray(out["vmap"]["converged"]) == 1)
    np.testing.assert_allclose(np.asarray(out["map"]["alignment"]), np.asarray(out["vmap"]["alignment"]),
                               rtol=0, atol=1e-10)
    # vmap: one factorisation per plain Newton step; map: chord steps factorise nothing
    assert counts["vmap"] == int(np.sum(np.asarray(out["vmap"]["iterations"])))
    assert counts["map"] < counts["vmap"] < int(np.sum(np.asarray(out["map"]["iterations"])))


def test_grid_order_visits_every_point_once_stepping_to_a_neighbour():
    """`grid_order` (the order `run_scan` hands points out in): a permutation of the row-major indices in which
    consecutive points differ by one step along one axis, so a continuation never jumps across the grid."""
    from rhjax.scan import grid_order

    for shape in ((5,), (3, 4), (2, 3, 4), (1, 3), (4, 1, 2)):
        order = grid_order(shape)
        assert sorted(order.tolist()) == list(range(int(np.prod(shape))))
        steps = np.abs(np.diff(np.array(np.unravel_index(order, shape)), axis=1)).sum(axis=0)
        assert np.all(steps == 1), (shape, steps)
    np.testing.assert_array_equal(grid_order((3, 4)), [0, 1, 2, 3, 7, 6, 5, 4, 8, 9, 10, 11])


def test_wall_scan_continues_from_the_previous_point_to_the_same_roots():
    """The wall's scan point runs as a continuation (`point.continued`): each point starts from the previous
    one's equilibrium and last tangent. Same alignments as each point alone (the Newton's tolerance), every
    point converged, fewer tangents assembled; a start that fails (here a NaN state) is retried from the
    membrane guess."""
    from rhjax.wall import shell_point_fn, wall_model

    from rhjax.linalg.sparse import resolve_solver

    point = shell_point_fn(wall_model(h=4))
    assert point.solver == resolve_solver("auto")  # what `run_scan` writes into the file
    pts = {"E_ratio": jnp.full(5, 0.7), "P_ratio": jnp.linspace(1.2, 2.4, 5)}
    chain = jax.block_until_ready(batched(point, shard=False)(pts))
    # one program for the points alone and for the failing start (a pytree's method: filter_jit, not jax.jit)
    step = eqx.filter_jit(point.continued)
    alone = [step({k: v[i] for k, v in pts.items()}, point.initial_state())[0] for i in range(5)]
    assert np.all(np.asarray(chain["converged"]) == 1)
    assert np.all(np.asarray(chain["annulus_compression"]) == 0)  # the paper's range: the annulus in tension
    np.testing.assert_allclose(np.asarray(chain["alignment"]), [float(o["alignment"]) for o in alone], rtol=0,
                               atol=1e-10)
    assert int(np.sum(chain["tangents"])) < sum(int(o["tangents"]) for o in alone)
    assert int(chain["tangents"][0]) == int(alone[0]["tangents"])  # the first point has no predecessor
    n_free, nnz = point.initial_state()[0].shape[0], point.initial_state()[1].shape[0]
    bad = (jnp.full(n_free, jnp.nan), jnp.zeros(nnz), jnp.asarray(True))
    p = {k: v[2] for k, v in pts.items()}
    out, (u, _, ok) = step(p, bad)
    assert bool(ok) and float(out["converged"]) == 1 and np.all(np.isfinite(np.asarray(u)))
    assert float(out["alignment"]) == pytest.approx(float(alone[2]["alignment"]), abs=1e-10)


def test_a_wall_scan_with_other_base_values_runs_the_same_batch_program():
    """Found by probing: `shell_point_fn` was a closure over the model and the base parameters, which the batch
    program took as a static argument, so a scan with another fixed value (`rhjax scan --turgor 0.3`), or a
    new point function of the same model, compiled the batch program again. It is a pytree now (`ShellPoint`):
    its numbers are arguments of the program. The outputs do change with the values."""
    from rhjax.wall import shell_point_fn, wall_model

    model = wall_model(h=4)
    pts = {"E_ratio": jnp.full(2, 0.7), "P_ratio": jnp.array([1.5, 2.0])}
    first = jax.block_until_ready(batched(shell_point_fn(model, model.params(turgor=0.2)), shard=False)(pts))
    with count_compiles() as compiles:
        other = jax.block_until_ready(batched(shell_point_fn(model, model.params(turgor=0.3, E=120.0)),
                                              shard=False)(pts))
        again = jax.block_until_ready(batched(shell_point_fn(model), shard=False)(pts))
    assert compiles == [], compiles
    assert np.all(np.asarray(other["converged"]) == 1)
    assert np.max(np.abs(np.asarray(other["max_deflection"]) - np.asarray(first["max_deflection"]))) > 1e-3
    np.testing.assert_allclose(np.asarray(again["alignment"]), np.asarray(first["alignment"]), rtol=0, atol=1e-12)


def test_wall_scan_batch_is_differentiable_like_the_model():
    """The scan point's Newton runs under `stop_gradient`, its root carries the implicit adjoint and the state
    carried to the next point carries no derivative: `jax.grad` through a continued batch equals
    `alignment_and_grad` at each point (the second started from the first) and a central difference."""
    from rhjax.wall import shell_point_fn, wall_model

    model = wall_model(h=4)
    fn = batched(shell_point_fn(model), shard=False)
    E = jnp.full(2, 0.7)

    def total(P):
        return jnp.sum(fn({"E_ratio": E, "P_ratio": P})["alignment"])

    P = jnp.array([1.6, 1.8])
    g = np.asarray(jax.grad(total)(P))
    for k in range(2):
        _, gk, _, _ = model.alignment_and_grad(model.params(E_ratio=0.7, P_ratio=float(P[k])))
        assert g[k] == pytest.approx(float(gk.P_ratio), rel=1e-8)
    fd = (float(total(P + jnp.array([0.0, 1e-5]))) - float(total(P - jnp.array([0.0, 1e-5])))) / 2e-5
    assert g[1] == pytest.approx(fd, rel=1e-6)


def test_run_scan_hands_out_points_in_grid_order(tmp_path):
    """`run_scan` gives its batches the grid's points in `grid_order` (neighbours follow each other), and a
    resume gives the missing ones in the same order."""
    from rhjax.scan import grid_order

    axes = {"x": np.arange(3.0), "y": np.arange(4.0)}
    seen = []

    def record(batch):
        seen.extend(zip(np.asarray(batch["x"]).tolist(), np.asarray(batch["y"]).tolist()))
        return {"f": np.asarray(batch["x"]) * 10 + np.asarray(batch["y"])}

    out = run_scan("order", _toy, axes, tmp_path / "o.h5", batch_size=4, progress=False, batch_fn=record)
    X, Y = np.meshgrid(axes["x"], axes["y"], indexing="ij")
    expected = list(zip(X.ravel()[grid_order((3, 4))].tolist(), Y.ravel()[grid_order((3, 4))].tolist()))
    assert seen == expected
    np.testing.assert_array_equal(out["f"], X * 10 + Y)


def test_a_cluster_scan_gives_every_worker_thread_a_batch(tmp_path, monkeypatch):
    """With a client, a small grid is split over the worker threads (batches of about n / threads points, rounded
    up to a power of two): 24 points on 2 threads with `batch_size=32` run as two batches of 16 (the second padded),
    on 8 threads as 6 batches of 4, where one process would run one batch. The numbers are the local scan's."""
    from rhjax import distributed as rd

    seen = []

    def fake_dask_batches(client, make_batch_fn, batches, retries=3):  # runs here, records each batch's size
        fn = make_batch_fn()
        for idx, batch in batches:
            seen.append(len(next(iter(batch.values()))))
            yield idx, jax.device_get(fn(batch))

    class FakeClient:
        def __init__(self, threads):
            self._threads = threads

        def nthreads(self):
            return {f"tcp://worker-{k}": 1 for k in range(self._threads)}

    monkeypatch.setattr(rd, "dask_batches", fake_dask_batches)
    axes = {"x": np.linspace(0, 1, 6), "y": [1.0, 2.0, 3.0, 4.0]}
    local = run_scan("toy", _toy, axes, tmp_path / "local.h5", batch_size=32, progress=False)
    for threads, sizes in ((2, [16, 16]), (8, [4] * 6)):
        seen.clear()
        out = run_scan("toy", _toy, axes, tmp_path / f"c{threads}.h5", batch_size=32, progress=False,
                       client=FakeClient(threads))
        assert seen == sizes
        np.testing.assert_array_equal(out["f"], local["f"])


def test_the_batch_size_defaults_to_the_point_functions_own(tmp_path, capsys):
    """`run_scan` without `batch_size` takes the point function's `batch_size` attribute (the wall scan's
    `rhjax.wall.SCAN_BATCH`), else 16; `rhjax scan --help` names the same default."""
    import functools

    from rhjax import cli
    from rhjax.wall import SCAN_BATCH

    axes = {"x": np.arange(5.0), "y": np.arange(8.0)}
    sizes = []

    def record(batch):
        sizes.append(len(batch["x"]))
        return {"f": np.asarray(batch["x"]) + np.asarray(batch["y"])}

    point = functools.partial(_toy)
    point.batch_size = 4
    run_scan("a", point, axes, tmp_path / "a.h5", progress=False, batch_fn=record)
    run_scan("b", _toy, axes, tmp_path / "b.h5", progress=False, batch_fn=record)
    assert sizes == [4] * 10 + [16] * 3
    with pytest.raises(SystemExit):
        cli.main(["scan", "--help"])
    assert f"default {SCAN_BATCH}: rhjax.wall.SCAN_BATCH" in " ".join(capsys.readouterr().out.split())


# ------------------------------------------------------------ found by probing the API (2026-12-25)

@pytest.mark.parametrize("kwargs, message", [
    (dict(point_fn=lambda p: {"v/w": p["x"]}), r"scan output name 'v/w': must be a non-empty string without '/'"),
    (dict(point_fn=lambda p: jnp.zeros(3) + p["x"]), r"'point_fn' must return a dict of scalars .* got ndarray"),
    (dict(point_fn=lambda p: {"v": jnp.zeros(3) + p["x"]}), r"output 'v' has shape \(3,\) per point"),
    (dict(axes={"a/b": [1.0, 2.0]}), r"scan axis name 'a/b'"),
    (dict(attrs={"kind": "shell"}), r"'attrs' may not set 'kind': the scan file's own attributes"),
    (dict(attrs={"rhjax_version": "0"}), r"'attrs' may not set 'rhjax_version'"),
    # found by probing (2026-12-25): an output 'done' was replaced by the done mask without a word, and an empty
    # attrs name ended in h5py's RuntimeError once the first batch was saved
    (dict(point_fn=lambda p: {"done": p["x"] * 2.0}), r"scan output name 'done' is reserved: it is run_scan's own "
                                                      r"mask of the computed points"),
    (dict(attrs={"": 1}), r"run_scan: parameter 'attrs' name '': must be a non-empty string without NUL"),
    (dict(attrs={"a\0b": 1}), r"run_scan: parameter 'attrs' name 'a\\x00b': must be a non-empty string"),
    (dict(attrs=[("h", 2.5)]), r"run_scan: parameter 'attrs' must be a Mapping or None, got list"),
    (dict(axes={".": [1.0, 2.0]}), r"scan axis name '.': must be a non-empty string without '/' or NUL, other than"),
    # found by probing (2026-12-25): an output that is no number was JAX's own TypeError, naming no output
    (dict(point_fn=lambda p: {"f": "x"}), r"run_scan: output 'f' of 'point_fn' is 'x' \(str\): a scan stores one "
                                          r"number per point and output"),
    (dict(point_fn=lambda p: {"f": p["x"], "g": None}), r"output 'g' of 'point_fn' is None \(NoneType\)"),
    (dict(attrs={"created": "today"}), r"'attrs' may not set 'created'"),
    (dict(attrs={"_units": "{}"}), r"'attrs' may not set '_units'"),
    (dict(units={"x": 1}), r"run_scan: parameter 'units' maps names to text, got 'x': 1"),
    (dict(descriptions=["x"]), r"run_scan: parameter 'descriptions' must be a Mapping or None, got list"),
])
def test_scan_names_and_outputs_that_would_spoil_its_file_are_refused(tmp_path, kwargs, message):
    kwargs = {"point_fn": _toy, "axes": {"x": [1.0, 2.0], "y": [1.0]}, **kwargs}
    with pytest.raises(ParameterError, match=message):
        run_scan("t", kwargs.pop("point_fn"), kwargs.pop("axes"), tmp_path / "s.h5", progress=False, **kwargs)
    assert os.listdir(tmp_path) == []


def test_a_nan_fixed_parameter_resumes(tmp_path):
    axes = {"x": [1.0, 2.0], "y": [1.0]}
    first = run_scan("t", _toy, axes, tmp_path / "s.h5", progress=False, attrs={"level": float("nan")})
    again = run_scan("t", _toy, axes, tmp_path / "s.h5", progress=False, attrs={"level": float("nan")})
    np.testing.assert_array_equal(again["g"], first["g"])


def test_a_damaged_scan_file_is_a_file_error(tmp_path):
    from rhjax.errors import FileError

    axes = {"x": [1.0, 2.0, 3.0], "y": [1.0]}
    run_scan("t", _toy, axes, tmp_path / "s.h5", progress=False)
    with h5py.File(tmp_path / "s.h5", "a") as f:
        del f["done"]
        f["done"] = np.ones(2, bool)
    with pytest.raises(FileError, match=r"'done' holds 2 values for a grid of 3 points \(damaged\)"):
        run_scan("t", _toy, axes, tmp_path / "s.h5", progress=False)
    run_scan("u", _toy, axes, tmp_path / "u.h5", progress=False)
    with h5py.File(tmp_path / "u.h5", "a") as f:
        f.attrs["signature"] = "[1, 2]"
    with pytest.raises(FileError, match=r"its signature is not a scan's \(a JSON list\)"):
        run_scan("u", _toy, axes, tmp_path / "u.h5", progress=False)


def test_a_slow_save_is_made_less_often_and_nothing_computed_is_lost(tmp_path, monkeypatch):
    """Each save rewrites the whole file (441 MB a batch on a 3000 x 3000 grid, found by probing): once a save
    takes longer than SAVE_ALWAYS_BELOW the file is written about every SAVE_EVERY saves' time, and what is
    not yet written is written when the scan ends, here by an error in the 30th batch."""
    import time

    import rhjax.scan as scan

    real, saves = scan._save, []

    def slow_save(*args):
        saves.append(int(args[5].sum()))  # points done at this save
        time.sleep(0.15)
        real(*args)

    monkeypatch.setattr(scan, "_save", slow_save)
    calls = []

    def batch_fn(batch):
        calls.append(1)
        if len(calls) == 30:
            raise RuntimeError("a failing batch")
        return {"g": np.asarray(batch["x"]) + np.asarray(batch["y"])}

    axes = {"x": np.arange(40.0), "y": [0.5]}
    with pytest.raises(RuntimeError, match="a failing batch"):
        run_scan("t", _toy, axes, tmp_path / "s.h5", batch_size=1, progress=False, batch_fn=batch_fn)
    assert len(saves) < 10 and saves[-1] == 29, saves  # 29 batches, a few saves, the last one on the error
    monkeypatch.setattr(scan, "_save", real)
    calls.clear()
    out = run_scan("t", _toy, axes, tmp_path / "s.h5", batch_size=1, progress=False,
                   batch_fn=lambda b: (calls.append(1), {"g": np.asarray(b["x"]) + np.asarray(b["y"])})[1])
    assert len(calls) == 11 and out["done"].all()  # only the 11 points not computed before
    np.testing.assert_array_equal(out["g"][:, 0], axes["x"] + 0.5)


class _ToyOn(eqx.Module):
    """A point function that says which solver it runs, as `rhjax.wall.ShellPoint` does."""

    solver: str = eqx.field(static=True)

    def __call__(self, p):
        return _toy(p)


def test_the_scan_file_says_every_solver_that_computed_its_points(tmp_path):
    """Found by probing: a scan file did not say which direct solver ran (the walls' scene files do). A resume
    by another solver (e.g. on a machine without PARDISO) adds its name; a point function without one writes none."""
    axes, out = {"x": np.linspace(0, 1, 4), "y": [1.0, 2.0]}, tmp_path / "s.h5"
    run_scan("toy", _toy, axes, tmp_path / "plain.h5", batch_size=4, progress=False)
    with h5py.File(tmp_path / "plain.h5") as f:
        assert "solver" not in f.attrs
    inner, calls = batched(_ToyOn("superlu"), shard=False), []

    def dies_after_one(batch):  # the first batch only, as a killed scan leaves it
        calls.append(1)
        if len(calls) > 1:
            raise RuntimeError("killed")
        return inner(batch)

    with pytest.raises(RuntimeError, match="killed"):
        run_scan("toy", _ToyOn("superlu"), axes, out, batch_size=4, progress=False, batch_fn=dies_after_one)
    with h5py.File(out) as f:
        assert f.attrs["solver"] == "superlu" and int(f["done"][()].sum()) == 4
    grid = run_scan("toy", _ToyOn("pardiso"), axes, out, batch_size=4, progress=False)
    assert grid["done"].all()
    with h5py.File(out) as f:
        assert f.attrs["solver"] == "pardiso, superlu"
    with pytest.raises(ParameterError, match="may not set 'solver'"):
        run_scan("toy", _toy, axes, tmp_path / "x.h5", attrs={"solver": "mine"}, progress=False)


def test_a_scan_file_describes_itself(tmp_path, monkeypatch):
    """Found by probing: a scan file's `axes/*` and `results/*` had no units or description, its root attributes
    (`E`, `turgor`, ...) no units and the file no `created`, where a scene file has all of them. The wall's point
    function says what its outputs are (`ShellPoint.output_docs`) and whose fields its axes are (`param_class`:
    `rhjax.spec.specs(WallParams)`); the caller's `units`/`descriptions` add to them; the root's units are the JSON
    `_units`; `created` is UTC, kept by a resume. A plain function's scan is described by the places of its names."""
    import datetime

    import rhjax.scan as scan
    from helpers import assert_self_describing
    from rhjax.spec import specs
    from rhjax.wall import WallParams, shell_point_fn, wall_model

    point = shell_point_fn(wall_model(h=4))
    spec = specs(WallParams)
    path = tmp_path / "wall.h5"
    start = datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0)
    run_scan("wall", point, {"P_ratio": [1.5, 2.0], "nu": [0.2]}, path, progress=False,
             attrs={"E": 100.0, "h": 4.0, "ratio_of": "turgor"}, units={"h": "µm"}, descriptions={"P_ratio": "mine"})
    assert_self_describing(path)
    with h5py.File(path) as f:
        assert dict(f["axes/nu"].attrs) == {"units": spec["nu"].unit, "description": spec["nu"].description}
        assert dict(f["axes/P_ratio"].attrs) == {"units": "1", "description": "mine"}
        assert set(f["results"]) == set(point.output_docs)  # every output of the wall's point is described
        for name, (unit, text) in point.output_docs.items():
            attrs = f["results"][name].attrs
            assert attrs["units"] == unit and attrs["description"].startswith(text), name
        assert f["results/max_deflection"].attrs["units"] == "µm"
        assert json.loads(f.attrs["_units"]) == {"E": "MPa", "h": "µm"}  # ratio_of has none
        created = datetime.datetime.fromisoformat(f.attrs["created"])
    assert created.utcoffset() == datetime.timedelta(0)
    assert start <= created <= datetime.datetime.now(datetime.timezone.utc)

    # a plain function: no units, each dataset described by its place; a resume keeps `created`
    axes, plain = {"x": np.linspace(0, 1, 4), "y": [1.0, 2.0]}, tmp_path / "plain.h5"
    inner, calls = batched(_toy, shard=False), []

    def dies_after_one(batch):
        calls.append(1)
        if len(calls) > 1:
            raise RuntimeError("killed")
        return inner(batch)

    with pytest.raises(RuntimeError, match="killed"):
        run_scan("toy", _toy, axes, plain, batch_size=4, progress=False, batch_fn=dies_after_one)
    with h5py.File(plain) as f:
        first = f.attrs["created"]
    monkeypatch.setattr(scan, "utc_now", lambda: "2999-01-01T00:00:00+00:00")
    assert run_scan("toy", _toy, axes, plain, batch_size=4, progress=False)["done"].all()
    assert_self_describing(plain)
    with h5py.File(plain) as f:
        assert f.attrs["created"] == first and f.attrs["_units"] == "{}"
        assert dict(f["axes/x"].attrs) == {"description": "the values of the scan axis 'x'"}  # no units
        assert f["results/f"].attrs["description"] == ("the point function's output 'f', on the grid (axes: x, y); "
                                                       "NaN where not computed")


def test_run_scan_names_its_file_as_a_result_and_read_result_gives_its_units(tmp_path):
    """Found by probing: `run_scan` wrote an HDF5 file named x.txt where `rhjax run` refuses the name; a scan's
    root units came back from `read_result` as raw JSON among its attributes."""
    from rhjax.errors import FileError
    from rhjax.io import read_result

    axes = {"x": np.linspace(0, 1, 3), "y": [1.0]}
    with pytest.raises(FileError, match=r"a result is an HDF5 file, name it FILE.h5"):
        run_scan("toy", _toy, axes, tmp_path / "x.txt", progress=False)
    assert not (tmp_path / "x.txt").exists()
    run_scan("toy", _toy, axes, tmp_path / "s.h5", progress=False, attrs={"L": 2.0}, units={"L": "µm"})
    back = read_result(tmp_path / "s.h5")
    assert back["units"]["L"] == "µm" and "_units" not in back["attrs"] and back["attrs"]["L"] == 2.0
