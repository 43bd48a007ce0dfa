"""Error types and the input checks that raise them before any JAX tracing."""

from __future__ import annotations

import math
from numbers import Real


class RhjaxError(Exception):
    """Base class of every error rhjax raises on purpose."""


class ParameterError(RhjaxError, ValueError):
    """A parameter is missing, non-finite, of the wrong type or outside its allowed range."""


class MeshError(RhjaxError, ValueError):
    """A mesh is empty, degenerate, inverted or otherwise unusable."""


class ConvergenceError(RhjaxError, RuntimeError):
    """A solver stopped without meeting its tolerance.

    Carries `iterations` and `residual` so callers (scans, optimisers) can log the failure.
    """

    def __init__(self, message: str, *, iterations: int | None = None, residual: float | None = None):
        super().__init__(message)
        self.iterations = iterations
        self.residual = residual


class StabilityError(RhjaxError, ValueError):
    """An explicit time step lies beyond the stability limit of the scheme."""


class FigureError(RhjaxError, RuntimeError):
    """A figure could not be drawn (its message names each figure and why); the results it shows are saved."""


class FileError(RhjaxError, OSError):
    """A file cannot be read or written: it names the file and what is wrong (missing, a folder, not
    writable, not an rhjax file, truncated or corrupt, being written by another process)."""


def format_interval(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    left = "(" if lo_open or lo is None else "["
    right = ")" if hi_open or hi is None else "]"
    lo_s = "-inf" if lo is None else f"{lo:g}"
    hi_s = "inf" if hi is None else f"{hi:g}"
    return f"{left}{lo_s}, {hi_s}{right}"


def check_real(
    name: str,
    value,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> float:
    """Return `value` as a float after checking it is a finite real in the given interval.

    Raises `ParameterError` naming the parameter and the allowed range.
    """
    interval = format_interval(lo, hi, lo_open, hi_open)
    if isinstance(value, bool) or not isinstance(value, (Real,)) and not _is_scalar_array(value):
        raise ParameterError(f"parameter '{name}' = {value!r}: must be a real number in {interval}")
    v = float(value)
    if not math.isfinite(v):
        raise ParameterError(f"parameter '{name}' = {v}: must be finite, in {interval}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ParameterError(f"parameter '{name}' = {v:g}: must be in {interval}")
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise ParameterError(f"parameter '{name}' = {v:g}: must be in {interval}")
    return v


def check_int(name: str, value, lo: int | None = None, hi: int | None = None) -> int:
    """Return `value` as an int after checking it is an integer in [lo, hi]."""
    interval = format_interval(lo, hi, False, False)
    if isinstance(value, bool) or not isinstance(value, int) and not (
        _is_scalar_array(value) and math.isfinite(float(value)) and float(value) == int(value)
    ):
        raise ParameterError(f"parameter '{name}' = {value!r}: must be an integer in {interval}")
    v = int(value)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ParameterError(f"parameter '{name}' = {v}: must be an integer in {interval}")
    return v


def check_bool(name: str, value) -> bool:
    """`value` when it is a bool (Python or numpy), else `ParameterError` (a word such as "no" is truthy)."""
    import numpy as np

    if not isinstance(value, (bool, np.bool_)):
        raise ParameterError(f"parameter '{name}' = {value!r}: must be True or False")
    return bool(value)


def check_choice(name: str, value, choices) -> str:
    """Check that `value` is one of `choices` (names: strings; anything else, e.g. an array, is refused before
    `in` compares it element by element)."""
    if not isinstance(value, str) or value not in choices:
        raise ParameterError(f"parameter '{name}' = {value!r}: must be one of {sorted(choices)}")
    return value


def _is_scalar_array(value) -> bool:
    # A 0-d numpy/jax number; numpy's bool_ is not one (it has a shape and a dtype, and True would read as 1).
    dtype = getattr(value, "dtype", None)
    return getattr(value, "shape", None) == () and dtype is not None and dtype.kind in ("i", "u", "f")


def check_array(
    name: str,
    value,
    shape: tuple[int | None, ...] | None = None,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    allow_scalar: bool = False,
):
    """Return `value` as a float64 numpy array after checking type, shape, finiteness and range.

    Host-side (call it before tracing; traced values cannot be checked). `shape` entries of `None`
    match any length; with `allow_scalar` a 0-d value is accepted as well. Raises `ParameterError`
    naming the parameter, the expected shape and the allowed range (and the first offending entry).
    """
    import numpy as np

    interval = format_interval(lo, hi, lo_open, hi_open)
    want = "" if shape is None else "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
    try:
        arr = np.asarray(value)
    except Exception:  # noqa: BLE001 - ragged sequences and other oddities
        raise ParameterError(f"parameter '{name}': cannot read {type(value).__name__} as an array of reals") from None
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise ParameterError(
            f"parameter '{name}' has dtype {arr.dtype}: must be real numbers in {interval}"
            + (f" with shape {want}" if want else "")
        )
    if shape is not None and not (allow_scalar and arr.ndim == 0):
        ok = arr.ndim == len(shape) and all(s is None or s == n for s, n in zip(shape, arr.shape))
        if not ok:
            scal = " or a scalar" if allow_scalar else ""
            raise ParameterError(f"parameter '{name}' has shape {arr.shape}: must have shape {want}{scal}")
    arr = arr.astype(np.float64)
    bad = ~np.isfinite(arr)
    if lo is not None:
        bad |= (arr < lo) | ((arr == lo) if lo_open else False)
    if hi is not None:
        bad |= (arr > hi) | ((arr == hi) if hi_open else False)
    if np.any(bad):
        idx = np.unravel_index(int(np.argmax(bad)), arr.shape) if arr.ndim else ()
        v = float(arr[idx])
        where = f"[{', '.join(map(str, idx))}]" if arr.ndim else ""
        n_bad = int(np.count_nonzero(bad))
        more = f" ({n_bad} entries out of range)" if n_bad > 1 else ""
        what = "must be finite, in" if not np.isfinite(v) else "must be in"
        raise ParameterError(f"parameter '{name}{where}' = {v:g}: {what} {interval}{more}")
    return arr


class ResourceError(RhjaxError, MemoryError):
    """A run would need more memory than is available (the message gives the estimate, `rhjax.resources`)."""


class PrecisionError(RhjaxError, RuntimeError):
    """JAX is set to single precision (x64 off): rhjax computes, and was verified, in float64 only."""


def check_x64(where: str) -> None:
    """`PrecisionError` when JAX's x64 mode is off: every solver tolerance and every verification in rhjax is
    made in float64, and with x64 off JAX silently computes in float32 (`import rhjax` turns x64 on; this
    catches a later `jax.config.update("jax_enable_x64", False)`)."""
    import jax

    if not jax.config.jax_enable_x64:
        raise PrecisionError(
            f"{where}: rhjax needs float64, but JAX's x64 mode is off (jax_enable_x64=False), so JAX would compute "
            "in float32, below the solvers' tolerances; turn it back on with "
            "jax.config.update('jax_enable_x64', True)")


#: How to make an argument of each public type, for the message when something else was passed.
_MADE_BY = {
    "CellMesh": "rhjax.cell_mesh(...)",
    "TriMesh": "rhjax.patch_mesh(...) or rhjax.rect_wall_mesh(...)",
    "WallModel": "rhjax.wall_model(...)",
    "PressureLoad": "rhjax.pressure_load(mesh, ...)",
}


def _type_names(cls) -> str:
    classes = cls if isinstance(cls, tuple) else (cls,)
    return " or ".join("None" if c is type(None) else c.__name__ for c in classes)


def check_call(where: str, **expected) -> None:
    """The checks at the top of a public function, before anything is built or traced: float64 on
    (`check_x64`), and each `name=(value, cls)` an instance of `cls` (a class or a tuple of them).

    Raises `ParameterError` naming the function, the argument, the expected type (and how to make one) and
    the type received, e.g. `solve_rop: parameter 'params' must be a RopParams, got dict: write
    RopParams(k2=0.02)`.
    """
    from collections.abc import Mapping

    check_x64(where)
    for name, (value, cls) in expected.items():
        if isinstance(value, cls):
            continue
        want = _type_names(cls)
        first = cls[0] if isinstance(cls, tuple) else cls
        made = f" (made by {_MADE_BY[first.__name__]})" if first.__name__ in _MADE_BY else ""
        hint = ""
        if isinstance(value, Mapping) and not made:
            # a dict of parameters where a parameter object is expected: show the spelling that works
            items = ", ".join(f"{k}={v!r}" for k, v in list(value.items())[:4]) + (", ..." if len(value) > 4 else "")
            hint = f": write {first.__name__}({items})"
        article = "an" if want[0] in "AEIOU" else "a"
        raise ParameterError(f"{where}: parameter '{name}' must be {article} {want}{made}, got {type(value).__name__}"
                             f"{hint}")


def cached(maxsize: int = 32):
    """`functools.lru_cache` for a public factory of numbers and strings (meshes, models), refusing an unhashable
    argument (a list, an array) by name with `ParameterError` rather than lru_cache's `TypeError: unhashable
    type`. `factory.__wrapped__` is the uncached function."""
    import functools
    import inspect

    import numpy as np

    def decorate(fn):
        inner = functools.lru_cache(maxsize=maxsize)(fn)
        signature = inspect.signature(fn)

        @functools.wraps(fn)
        def factory(*args, **kwargs):
            # one key per call, however it is spelled: `patch_mesh(20.0, 2.5, h=2)` and `patch_mesh(h=2)` are the same
            # mesh object (two objects built the mesh and its shell system twice; a model holding a measured time
            # compiled its programs again, found by probing)
            bound = signature.bind(*args, **kwargs)
            bound.apply_defaults()
            cacheable = True
            for name, value in list(bound.arguments.items()):
                if isinstance(value, (np.generic, np.ndarray)) or type(value).__module__.startswith("jax"):
                    # a 0-d real array or numpy scalar is its number (`h=jnp.float64(3.0)` was refused as
                    # unhashable); a bool or complex one goes to the factory's checks, uncached (found by probing)
                    kind = getattr(value, "dtype", None)
                    if np.ndim(value) == 0 and kind is not None and (np.issubdtype(kind, np.integer)
                                                                    or np.issubdtype(kind, np.floating)):
                        value = bound.arguments[name] = np.asarray(value).item()
                    elif np.ndim(value) == 0:
                        cacheable = False
                        continue
                if not isinstance(value, (int, float, str, type(None))):
                    # a complex 3+0j or a numpy bool equals 3.0 or 1 (same hash): the cache would hand back the mesh
                    # of the number made earlier where the factory refuses the value itself (found by probing)
                    cacheable = False
                try:
                    hash(value)
                except TypeError:
                    raise ParameterError(f"{fn.__name__}: parameter '{name}' = {value!r}: must be a number or a "
                                         f"string, not {type(value).__name__}") from None
                default = signature.parameters[name].default
                # the cache takes True for 1 (equal and of one hash): a bool where the default is a number would be
                # handed the model of 1 made earlier instead of being refused by the factory's own checks
                if (isinstance(value, bool) != isinstance(default, bool) and default is not inspect.Parameter.empty
                        and default is not None):
                    kind = "True or False" if isinstance(default, bool) else (
                        "a number" if isinstance(default, (int, float)) else f"a {type(default).__name__}")
                    raise ParameterError(f"{fn.__name__}: parameter '{name}' = {value!r}: must be {kind}")
                # and 40.0 for 40: a float where a count belongs would be handed the mesh of 40 made earlier; the
                # factory's own checks answer it instead, uncached
                if (isinstance(default, int) and not isinstance(default, bool)
                        and not isinstance(value, (int, np.integer))):
                    cacheable = False
            return inner(*bound.args, **bound.kwargs) if cacheable else fn(*bound.args, **bound.kwargs)

        factory.cache_info, factory.cache_clear = inner.cache_info, inner.cache_clear
        return factory

    return decorate


def check_solution(where: str, name: str, value, *, nonnegative: bool = False, hint: str = ""):
    """`value` (a solver's result) when it is finite (and, with `nonnegative`, ≥ 0 up to rounding), else
    `ConvergenceError` naming the function, the field, how many entries failed and `hint` (the likely cause).

    Host-side: a traced value (under `jit`, `grad`, `vmap`) is returned unchecked.
    """
    import jax
    import numpy as np

    if isinstance(value, jax.core.Tracer):
        return value
    a = np.asarray(value, float)
    bad = ~np.isfinite(a)
    what = "NaN or Inf"
    if nonnegative and not bad.any():
        bad = a < -1e-9 * max(float(np.abs(a).max(initial=0.0)), 1e-300)
        what = f"negative (min {a.min():.3g})"
    if bad.any():
        raise ConvergenceError(f"{where}: {int(bad.sum())} of {a.size} values of '{name}' are {what}"
                               + (f": {hint}" if hint else ""))
    return value
