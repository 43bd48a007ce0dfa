"""Parameter scans: a grid of points evaluated in batches by one compiled function, streamed to HDF5.

The batch function is `jax.vmap(point_fn)` (or the points one after another, for points whose cost is control
flow, optionally carrying a state from each point to the next: `batched`)
under one `eqx.filter_jit` (a plain point function is static; a pytree one, such as the wall's `ShellPoint`,
passes its arrays as arguments, so other base values run the same program), optionally
with its batch split over every local device (one slice per device, each run in its own thread), so the same
code uses several CPU devices or GPUs. Batches are
padded to one fixed size, so a point function compiles once whatever the grid, and a second scan of it
compiles nothing.

Results go to an HDF5 file after every batch (atomically: a kill leaves the last complete batch
on disk). Re-running the same scan on the same file resumes: finished points are read back, not
recomputed. A file written by another rhjax version, another scan name or another grid is refused.
"""

from __future__ import annotations

import functools
import itertools
import json
import os
import time
import warnings
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._version import __version__
from .errors import FileError, ParameterError, check_bool, check_call, check_int
from .io import atomic_h5, check_name, check_result_path, exclusive, open_h5, reading, utc_now
from .spec import specs


# `point_fn` goes through `eqx.filter_jit`: a plain function is a static argument (the compiled batch program is
# keyed on it, so scanning the same function again compiles nothing), and a pytree point function
# (`rhjax.wall.ShellPoint`) passes its arrays as arguments, so another one of the same structure — other base
# values of the same model — runs the same program (found by probing: a closure over the base parameters
# compiled the batch program again for every new fixed value of a scan).
@eqx.filter_jit
def _vmapped(point_fn: Callable, batch):
    return jax.vmap(point_fn)(batch)


@eqx.filter_jit
def _mapped(point_fn: Callable, batch):
    # One point after another in one compiled loop: the point's own control flow stays control flow (under
    # `vmap` a `cond` on a batched flag computes both branches), and a converged point stops paying.
    continued = getattr(point_fn, "continued", None)
    if continued is None:
        return jax.lax.map(point_fn, batch)
    # A point that can start from its predecessor's state (`continued(p, state) -> (outputs, state)`, the
    # first from `initial_state()`): the batch is a continuation along the scan's order (`grid_order`).
    _, outputs = jax.lax.scan(lambda state, p: continued(p, state)[::-1], point_fn.initial_state(), batch)
    return outputs


def batched(point_fn: Callable, *, shard: bool = True, vectorize: bool | None = None) -> Callable:
    """The batch function of `point_fn` (dict of scalars -> dict of scalars): `jax.vmap(point_fn)`, jitted.

    `vectorize=False` runs the points of a batch one after another (`jax.lax.map`, or `jax.lax.scan` with a
    carried state, below) instead: better for a point
    whose cost is data-dependent control flow (the wall's Newton: chord steps, converged points stop paying)
    than a vmap, which runs every point to the slowest one and computes both sides of every branch. Default:
    the point function's own `vectorize` attribute (`rhjax.wall.shell_point_fn` sets False), else True.

    A point function run one after another may also carry a state from each point to the next (a
    continuation: the wall's point starts its Newton from the previous point's equilibrium and tangent): it
    then has the attributes `continued(point, state) -> (outputs, state)` and `initial_state()` (the state
    before a batch's first point). How points fall into batches is not fixed (a resumed scan, a cluster, the
    device count), so its results should not depend on the previous point beyond its solver's tolerance (the
    wall's: the same root from another start); diagnostics of the path (iterations) may.

    With `shard` and more than one device the batch is split into one slice per device, each slice placed on
    its device and run by the same jitted vmap in its own thread (XLA releases the GIL while a program runs),
    with MKL's threads for the host solves limited to the slice's share of the cores
    (`linalg.sparse.pardiso_threads`); the batch size must then be a multiple of `jax.device_count()`
    (`run_scan` pads to ensure it). Not an SPMD-sharded jit: there XLA put the wall's host solve (then a `pure_callback`) on device 0 only and the other
    devices wait in a collective that never completes (the wall model on 2 CPU devices hung, then aborted).
    One compile per device. The slices' programs run at the same time, so a point function must not make
    batched LAPACK calls that jaxlib splits over its thread pool (on a 2-core CPU two such calls wait for each
    other for ever): solve with `rhjax.linalg.dense` instead of `jnp.linalg.solve` / `jax.scipy.linalg`.
    """
    if vectorize is None:
        vectorize = bool(getattr(point_fn, "vectorize", True))
    program = _vmapped if vectorize else _mapped
    devices = jax.devices()
    if not shard or len(devices) == 1:
        return functools.partial(program, point_fn)

    def run(batch):
        n = len(devices)
        size = len(next(iter(batch.values())))
        if size % n:
            raise ValueError(f"batch of {size} points: must be a multiple of the {n} devices")
        k = size // n
        # The slices run side by side: each one's host solves get its share of the cores (MKL would give every
        # solve all of them; 2 devices on 2 cores, batch of 32 at h = 1: 1.17–1.20× one device, 1.53–1.56× so).
        from .linalg.sparse import pardiso_threads  # noqa: PLC0415
        from .resources import usable_cores  # noqa: PLC0415

        with pardiso_threads(len(usable_cores()) // n), ThreadPoolExecutor(max_workers=n) as pool:
            # blocked on inside the block: dispatch is asynchronous, and the solves must run under its limit
            parts = list(pool.map(lambda d: jax.block_until_ready(program(point_fn, jax.device_put(
                {name: v[d * k:(d + 1) * k] for name, v in batch.items()}, devices[d]))), range(n)))
        return jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *parts)

    return run


def grid_points(axes: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The Cartesian product of `axes` as flat arrays (row-major: the last axis varies fastest)."""
    names = list(axes)
    pts = np.array(list(itertools.product(*(np.asarray(axes[n], float) for n in names))), float)
    return {n: pts[:, i] for i, n in enumerate(names)}


def grid_order(shape: tuple[int, ...]) -> np.ndarray:
    """The flat (row-major) indices of a grid in boustrophedon order: the last axis runs forward, then
    backward, ..., and so on for every axis, so that consecutive points are always neighbours on the grid
    (a continuation along the scan — `batched`'s carried state — then never jumps across it)."""
    shape = tuple(int(k) for k in shape)
    walk = np.indices(shape).reshape(len(shape), -1)  # row-major traversal coordinates
    coords = walk.copy()
    for k in range(1, len(shape)):
        # axis k runs backward on every other sweep: the parity of how many sweeps of it came before
        sweeps = np.ravel_multi_index(tuple(walk[:k]), shape[:k])
        coords[k] = np.where(sweeps % 2 == 1, shape[k] - 1 - walk[k], walk[k])
    return np.ravel_multi_index(tuple(coords), shape)


def _jsonable(v):
    if isinstance(v, (np.generic, np.ndarray)):
        return np.asarray(v).tolist()
    return v if isinstance(v, (int, float, str, bool, type(None), list, dict)) else str(v)


def _signature(name: str, axes: Mapping[str, np.ndarray], attrs: Mapping[str, object] | None) -> dict:
    """What makes two scans the same: the name, the grid and every fixed parameter (`attrs`)."""
    return {"name": name, "axes": {k: np.asarray(v, float).round(14).tolist() for k, v in axes.items()},
            "fixed": {k: _jsonable(v) for k, v in (attrs or {}).items()}}


#: Largest grid `run_scan` accepts (its points are held in memory): split a larger scan into several files.
MAX_POINTS = 10_000_000


def check_grid(axes: Mapping[str, np.ndarray]) -> tuple[tuple[int, ...], int]:
    """`(shape, number of points)` of the grid, or `ParameterError` when it exceeds `MAX_POINTS`."""
    shape = tuple(len(v) for v in axes.values())
    n = int(np.prod(shape, dtype=float))
    if n > MAX_POINTS:
        raise ParameterError(f"scan grid of {' x '.join(map(str, shape))} = {n:.3g} points: more than {MAX_POINTS:.0e}; "
                             "split it into several scans")
    return shape, n


def run_scan(
    name: str,
    point_fn: Callable,
    axes: Mapping[str, np.ndarray],
    out: str | os.PathLike,
    *,
    batch_size: int | None = None,
    shard: bool = True,
    progress: bool = True,
    batch_fn: Callable | None = None,
    attrs: Mapping[str, object] | None = None,
    client=None,
    retries: int = 3,
    units: Mapping[str, str] | None = None,
    descriptions: Mapping[str, str] | None = None,
) -> dict[str, np.ndarray]:
    """Evaluate `point_fn` on the grid `axes`, resumably, and return every output on the grid.

    **Main arguments:**

    - `name`: what is scanned (stored; a file of another name is refused on resume).
    - `point_fn`: pure JAX function of a dict of scalar parameters returning a dict of scalars.
    - `axes`: `{parameter: 1-D values}`; the scan covers their Cartesian product.
    - `out`: HDF5 file; written after every batch (for a grid so large that one save is slow, at most ~10 % of
      the run: `SAVE_ALWAYS_BELOW`), resumed if it exists.

    **Other arguments:**

    - `batch_size`: points per compiled call (rounded up to a multiple of the device count); default the point
      function's own `batch_size` attribute (`rhjax.wall.shell_point_fn`: `rhjax.wall.SCAN_BATCH`), else 16.
    - `shard`: split each batch over all devices.
    - `progress`: show a progress bar (tqdm) on stderr.
    - `batch_fn`: an already compiled batch function (reuse one across scans to avoid recompiling).
    - `attrs`: the fixed parameters of the scan (every one that changes a result), stored as root attributes;
      a resume with a different value is refused, naming the parameter.
    - `client`: a `distributed.Client` (see `rhjax.distributed.cluster_client`): the batches run on its workers,
      this process stays the only writer of `out` (same file, same resume). `point_fn` must then be
      picklable: a module-level function or a `functools.partial` of one. `shard` applies on each worker.
    - `retries`: with `client`, times a batch that raised is re-run (a batch whose worker died is re-run
      by Dask anyway).
    - `units`, `descriptions`: `{name: text}` of axes, outputs and `attrs` entries, beside what the point
      function says itself (below); written with the datasets (`units`, `description`) and, for `attrs`, in the
      root attribute `_units` (JSON), as a scene file's parameters.

    The file describes itself: every dataset has a `description` (and `units` where known), the root the
    attributes `created` (UTC, ISO 8601: when the file was first written; a resume keeps it) and `_units`. A point
    function may say what its names mean: `param_class`, the parameter class its axes are fields of
    (`rhjax.spec.specs`: their unit and meaning, also for `attrs` of the same names), and `output_docs`,
    `{output: (units, description)}` (`rhjax.wall.ShellPoint` has both); a plain function needs neither.
    A point function with `check_axes(axes)` has it run before anything is computed or written
    (`rhjax.wall.ShellPoint`: every axis a wall parameter, every value in its range).

    A point function with a `solver` attribute (`rhjax.wall.ShellPoint`: the sparse direct solver its Newton runs,
    resolved) has it written as the file's root attribute `solver`; a resume that runs another adds its name
    (`"pardiso, superlu"`), so the file says every solver that computed its points.

    Returns `{output: array of shape [len(a) for a in axes.values()]}`, plus the `done` mask.
    """
    check_call("run_scan", name=(name, str), axes=(axes, Mapping), out=(out, (str, os.PathLike)),
               attrs=(attrs, (Mapping, type(None))), units=(units, (Mapping, type(None))),
               descriptions=(descriptions, (Mapping, type(None))))
    check_result_path(out)  # a result is an HDF5 file named .h5 or .hdf5, as `rhjax run`'s (it wrote x.txt)
    shard, progress = check_bool("shard", shard), check_bool("progress", progress)  # the word "no" is truthy
    for what, texts in (("units", units), ("descriptions", descriptions)):
        for k, v in (texts or {}).items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise ParameterError(f"run_scan: parameter '{what}' maps names to text, got {k!r}: {v!r}")
    if not callable(point_fn):
        raise ParameterError(f"run_scan: parameter 'point_fn' must be a function of a dict of scalars, got "
                             f"{type(point_fn).__name__}")
    if not axes:
        raise ParameterError("parameter 'axes': a scan needs at least one axis")
    for k in axes:
        _check_name("axis", k)
    for k in attrs or {}:  # stored as root attributes when the first batch is saved: refused before it runs
        check_name("run_scan: parameter 'attrs'", k, attribute=True)
    reserved = sorted(set(attrs or {}) & _RESERVED_ATTRS)
    if reserved:
        raise ParameterError(f"run_scan: parameter 'attrs' may not set {', '.join(map(repr, reserved))}: the scan file's "
                             f"own attributes ({', '.join(sorted(_RESERVED_ATTRS))})")
    for k, v in axes.items():
        try:
            v = np.asarray(v, float)
        except (TypeError, ValueError):
            raise ParameterError(f"scan axis '{k}' = {v!r}: must be a non-empty 1-D array of finite reals") from None
        if v.ndim != 1 or v.size == 0 or not np.all(np.isfinite(v)):
            raise ParameterError(f"scan axis '{k}': must be a non-empty 1-D array of finite values")
    check_axes = getattr(point_fn, "check_axes", None)
    if check_axes is not None:  # before any batch: a point that ignored an axis returned one value along it
        check_axes({k: np.asarray(v, float) for k, v in axes.items()})
    if batch_size is not None:
        batch_size = check_int("batch_size", batch_size, 1)
    retries = check_int("retries", retries, 0)
    shape, n = check_grid(axes)
    if client is not None and batch_fn is not None:
        raise ParameterError("run_scan: 'batch_fn' is a compiled local function; with 'client' the workers compile "
                             "their own, give only 'point_fn'")
    # With a client the batches are split over the workers' devices, not this process's.
    n_dev = jax.device_count() if shard and client is None else 1
    if batch_size is None:
        batch_size = getattr(point_fn, "batch_size", None) or 16
    # A batch is allocated (and computed) whole: never much larger than the grid. Capped at the power of two
    # above the grid size, so small grids of different sizes still share one compiled batch size.
    batch_size = max(1, min(int(batch_size), 1 << (n - 1).bit_length()))
    if client is not None:  # a small grid is split over the worker threads: batches of about n / threads points,
        # rounded up to a power of two (nearby grid sizes share a compiled batch; a padded point of a continuation
        # repeats its neighbour and costs one residual)
        threads = max(1, sum(client.nthreads().values()))
        batch_size = min(batch_size, 1 << (-(-n // threads) - 1).bit_length())
    batch_size = -(-batch_size // n_dev) * n_dev
    points = grid_points(axes)
    signature = _signature(name, axes, attrs)
    with exclusive(out) as out:
        if client is None:
            fn = batch_fn or batched(point_fn, shard=shard)

            def run(batches):
                return ((idx, jax.device_get(fn(batch))) for idx, batch in batches)
        else:
            from .distributed import dask_batches
            run = functools.partial(dask_batches, client, functools.partial(batched, point_fn, shard=shard),
                                    retries=retries)
        solver = getattr(point_fn, "solver", None)

        def outputs_of():  # the point function's output names, traced without computing (`jax.eval_shape`)
            return _traced_outputs(point_fn, axes)

        return _scan(name, run, axes, out, points, shape, n, signature, batch_size, progress, attrs,
                     None if solver is None else str(solver), outputs_of, _docs(point_fn, units, descriptions))


def _docs(point_fn, units, descriptions) -> tuple[dict, dict]:
    """`(units, descriptions)` of a scan's names: from the specs of the point function's `param_class`, then its
    `output_docs`, then the caller's (`run_scan`'s `units`, `descriptions`); empty units are none."""
    cls = getattr(point_fn, "param_class", None)
    spec = specs(cls) if cls is not None else {}
    docs = dict(getattr(point_fn, "output_docs", None) or {})
    u = {k: s.unit for k, s in spec.items()} | {k: d[0] for k, d in docs.items()} | dict(units or {})
    d = {k: s.description for k, s in spec.items()} | {k: d[1] for k, d in docs.items()} | dict(descriptions or {})
    return {k: v for k, v in u.items() if v}, d


def _is_number(v) -> bool:
    """A number or a numeric array, traced or not (what a scan stores per point): no string, None or object."""
    dtype = getattr(v, "dtype", None)
    if dtype is None:
        try:
            dtype = np.asarray(v).dtype
        except (TypeError, ValueError):  # a ragged list
            return False
    return np.dtype(dtype).kind in "biuf"


def _not_a_number(name, value) -> ParameterError:
    return ParameterError(f"run_scan: output {name!r} of 'point_fn' is {value!r} ({type(value).__name__}): a scan "
                          f"stores one number per point and output")


def _traced_outputs(point_fn, axes) -> set:
    """The names of `point_fn`'s outputs at one point, traced without computing (`jax.eval_shape`); an output that
    is no number is refused naming it (found by probing: a string gave JAX's own TypeError)."""
    not_numbers = {}

    def numbers_only(p):
        outputs = point_fn(p)
        if not isinstance(outputs, Mapping):
            raise ParameterError(f"run_scan: 'point_fn' must return a dict of scalars (one number per output), got "
                                 f"{type(outputs).__name__}")
        not_numbers.update({k: v for k, v in outputs.items() if not _is_number(v)})
        return {k: v for k, v in outputs.items() if k not in not_numbers}

    names = set(jax.eval_shape(numbers_only, {k: jax.ShapeDtypeStruct((), jnp.float64) for k in axes}))
    if not_numbers:
        raise _not_a_number(*next(iter(not_numbers.items())))
    return names | set(not_numbers)


#: A scan's file is written after every batch while one save takes less than this (s); beyond, once the time
#: since the last save is `SAVE_EVERY` times what that save took (writing ≤ ~1/SAVE_EVERY of the run; a
#: SIGKILL then loses at most that long of computed points, a SIGINT, SIGTERM or an error none).
SAVE_ALWAYS_BELOW = 0.1
SAVE_EVERY = 10.0

#: Root attributes of a scan file that `run_scan` writes itself (an `attrs` entry of the same name would
#: overwrite them and make the file unreadable as a scan).
_RESERVED_ATTRS = frozenset({"rhjax_version", "scan", "signature", "kind", "solver", "created", "_units"})


#: Outputs of `run_scan` it returns itself, beside the point function's (an output of that name would be
#: replaced by it without a word).
_RESERVED_OUTPUTS = {"done": "run_scan's own mask of the computed points"}


def _check_name(what: str, name) -> str:
    """An axis or output name is an HDF5 dataset name (`rhjax.io.check_name`); `done` is no output's."""
    return check_name(f"scan {what}", name, reserved=_RESERVED_OUTPUTS if what == "output" else None)


def _check_outputs(outputs, n_points: int):
    """The outputs of one batch: a mapping of output names to one number per point (`(batch,)` arrays)."""
    if not isinstance(outputs, Mapping):
        raise ParameterError(f"run_scan: 'point_fn' must return a dict of scalars (one number per output), got "
                             f"{type(outputs).__name__}")
    for k, v in outputs.items():
        _check_name("output", k)
        if not _is_number(v):  # None (a pytree without leaves) passed vmap
            raise _not_a_number(k, v)
        if np.ndim(v) != 1 or np.shape(v)[0] < n_points:
            raise ParameterError(f"run_scan: output {k!r} has shape {np.shape(v)[1:]} per point: a scan stores one "
                                 f"number per point and output (return each component as its own output)")


def _pending_batches(points, todo, batch_size):
    """`(indices, batch)` for the points `todo`, each batch padded to `batch_size` by repeating its last point."""
    for start in range(0, len(todo), batch_size):
        idx = todo[start:start + batch_size]
        pad = np.concatenate([idx, np.full(batch_size - len(idx), idx[-1])])
        yield idx, {k: np.asarray(v[pad]) for k, v in points.items()}


def _outputs_differ(name, out, outputs, results):
    return ParameterError(f"scan {name!r}: the point function returns the outputs {sorted(outputs)}, but {out} "
                          f"holds {sorted(results)}: a scan resumes with the point function that began it; write "
                          f"another point function's scan to a new file")


def _scan(name, run, axes, out, points, shape, n, signature, batch_size, progress, attrs, solver=None,
          outputs_of=None, docs=({}, {})):
    # `run` maps the pending batches to their `(indices, outputs)`, in any order (a cluster returns them
    # as they finish). Each is written to the file before the next is taken while a save is cheap; once a save
    # costs more than `SAVE_ALWAYS_BELOW` (the file is rewritten whole: 441 MB per batch on a 3000 x 3000 grid),
    # the file is written when the time since the last save is `SAVE_EVERY` of those saves, so writing takes at
    # most ~1/SAVE_EVERY of the run; batches not yet written are written when the loop ends for any reason.
    done = np.zeros(n, bool)
    results: dict[str, np.ndarray] = {}
    solvers = set() if solver is None else {solver}
    created = utc_now()
    if out.exists():
        done, results, stored_solver, created = _load_for_resume(out, signature, created)
        solvers |= {s for s in stored_solver.split(", ") if s}  # every solver that computed points of this file
    if solvers:
        attrs = {**(attrs or {}), "solver": ", ".join(sorted(solvers))}

    order = grid_order(shape)  # neighbours follow each other (`batched`'s continuation)
    todo = order[~done[order]]
    if results and not len(todo) and outputs_of is not None:
        # a finished file computes no batch, whose outputs would be checked below: another point function
        # returned the old results as its own (found by probing); its outputs are traced instead (no compile)
        outputs = outputs_of()
        if outputs != set(results):
            raise _outputs_differ(name, out, outputs, results)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n, initial=n - len(todo), desc=name, unit="pt")
    saved = {"at": time.perf_counter(), "took": 0.0, "pending": False}

    def save():
        tic = time.perf_counter()
        _save(out, signature, name, axes, points, done, results, attrs, docs, created)
        saved.update(at=time.perf_counter(), took=time.perf_counter() - tic, pending=False)

    try:
        for idx, outputs in run(_pending_batches(points, todo, batch_size)):
            _check_outputs(outputs, len(idx))
            if results and set(outputs) != set(results):
                # another point function on a resumed file: its points done before would keep NaN in the new
                # outputs and lose the old ones, all marked done (found by probing)
                raise _outputs_differ(name, out, outputs, results)
            for k, v in outputs.items():
                v = np.asarray(v)[: len(idx)]
                if k not in results:
                    results[k] = np.full(n, np.nan, dtype=np.result_type(v.dtype, np.float64))
                results[k][idx] = v
            done[idx] = True
            saved["pending"] = True
            if saved["took"] < SAVE_ALWAYS_BELOW or time.perf_counter() - saved["at"] >= SAVE_EVERY * saved["took"]:
                save()
            if bar is not None:
                bar.update(len(idx))
    except TypeError as err:
        # JAX's own error for an output that is no number (a string) names no output: traced again to name it
        if outputs_of is not None:
            try:
                outputs_of()
            except ParameterError as named:
                raise named from err
            except Exception:  # noqa: BLE001 - not that: the batch's own error stands
                pass
        raise
    finally:  # an exception, Ctrl-C or the end: what was computed is kept
        if saved["pending"]:
            save()
        if bar is not None:
            bar.close()
    if not out.exists():  # an already complete grid of zero pending points still gets its file
        _save(out, signature, name, axes, points, done, results, attrs, docs, created)
    # a point whose solve failed is finished (a resume would compute the same) but must not pass unnoticed
    bad = np.zeros(n, bool)
    for v in results.values():
        if np.issubdtype(v.dtype, np.floating):
            bad |= done & ~np.isfinite(v)
    if bad.any():
        first = {k: float(v[np.flatnonzero(bad)[0]]) for k, v in points.items()}
        warnings.warn(f"scan '{name}': {int(bad.sum())} of {n} points have non-finite outputs (the solve failed "
                      f"there; first at {first}); they are kept as NaN in {out}", RuntimeWarning, stacklevel=3)
    grid = {k: v.reshape(shape) for k, v in results.items()}
    grid["done"] = done.reshape(shape)
    return grid


def _load_for_resume(path: Path, signature: dict, created: str):
    refuse = "refusing to resume (use another --out or delete the file)"
    with open_h5(path, kind="scan") as f, reading(path, "the scan"):
        version = f.attrs.get("rhjax_version")
        if version != __version__:
            raise ParameterError(f"scan file {path} was written by rhjax {version}, this is {__version__}: {refuse}")
        stored = json.loads(f.attrs.get("signature", "{}"))
        if not isinstance(stored, dict):
            raise FileError(f"scan file {path}: its signature is not a scan's (a JSON {type(stored).__name__}): {refuse}")
        if stored.get("name") != signature["name"]:
            raise ParameterError(f"scan file {path} holds a different scan ('{stored.get('name')}', not "
                                 f"'{signature['name']}'): {refuse}")
        # in order: the results are stored flat in the first scan's axis order, so the same axes named in
        # another order are another grid (a dict comparison ignores the order and reshaped the old data wrongly)
        old_axes, new_axes = stored.get("axes", {}), signature["axes"]
        if list(old_axes.items()) != list(new_axes.items()):
            same_axes = old_axes == new_axes
            raise ParameterError(
                f"scan file {path} holds a different scan ("
                + (f"the same axes in another order: ({', '.join(old_axes)}), this scan ({', '.join(new_axes)})"
                   if same_axes else "its grid differs") + f"): {refuse}")
        old, new = stored.get("fixed", {}), signature["fixed"]
        for k in sorted(set(old) | set(new)):
            if json.dumps(old.get(k)) != json.dumps(new.get(k)):  # as text: a NaN equals a NaN
                raise ParameterError(f"scan file {path} was made with {k} = {old.get(k)}, this scan has {k} = "
                                     f"{new.get(k)}: {refuse}")
        done = f["done"][()].reshape(-1).astype(bool)
        results = {k: f["results"][k][()].reshape(-1) for k in f["results"]}
        solver = f.attrs.get("solver", "")
        solver = solver if isinstance(solver, str) else ""
        created = f.attrs.get("created", created)  # when the file was first written (a file without: now)
        created = created if isinstance(created, str) else str(created)
    n = int(np.prod([len(v) for v in signature["axes"].values()]))
    for what, v in (("done", done), *((f"results/{k}", v) for k, v in results.items())):
        if v.shape != (n,):
            raise FileError(f"scan file {path}: '{what}' holds {v.size} values for a grid of {n} points (damaged): "
                            f"{refuse}")
    return done, results, solver, created


def _save(path, signature, name, axes, points, done, results, attrs, docs=({}, {}), created=None):
    # `docs`: `(units, descriptions)` by name (`_docs`); a name without a description gets its place in the scan
    units, descriptions = docs
    order = ", ".join(axes)
    with atomic_h5(path) as f:
        f.attrs["rhjax_version"] = __version__
        f.attrs["scan"] = name
        f.attrs["signature"] = json.dumps(signature)
        f.attrs["kind"] = "scan"
        f.attrs["created"] = created or utc_now()
        for k, v in (attrs or {}).items():
            f.attrs[k] = v if isinstance(v, (int, float, str)) else json.dumps(v, default=str)
        f.attrs["_units"] = json.dumps({k: units[k] for k in attrs or {} if k in units})
        shape = tuple(len(v) for v in axes.values())
        g = f.create_group("axes")
        for k, v in axes.items():
            g[k] = np.asarray(v, float)
            _describe(g[k], k, units, descriptions, f"the values of the scan axis {k!r}", "")
        g.attrs["order"] = json.dumps(list(axes))
        f["done"] = done.reshape(shape)
        f["done"].attrs["description"] = f"True where the point has been computed (axes: {order})"
        g = f.create_group("results")
        for k, v in results.items():
            g[k] = v.reshape(shape)
            _describe(g[k], k, units, descriptions, f"the point function's output {k!r}",
                      f", on the grid (axes: {order}); NaN where not computed")


def _describe(dataset, key, units, descriptions, otherwise, where):
    if key in units:
        dataset.attrs["units"] = units[key]
    dataset.attrs["description"] = (descriptions.get(key) or otherwise) + where
