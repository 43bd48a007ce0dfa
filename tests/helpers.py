"""Test helpers written once: a finite-difference derivative check, a pytree comparison, a compile counter,
the primitives a program holds, and a check that a result file describes each of its datasets.

`fd_check` compares a derivative (from `jax.grad`, `jax.jvp`, or one the caller already computed, e.g. by an
implicit adjoint) with a central difference, component by component or along one direction, asserts the
tolerance and returns the errors so a test can print them. `tree_allclose` compares two pytrees leaf by leaf.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["count_compiles", "fd_check", "holds_host_callback", "primitive_counts", "tree_allclose"]

# Central-difference stencils: offsets (in units of the step) and weights; order 2 and order 4.
_STENCILS = {2: ((1.0, -1.0), (0.5, -0.5)), 4: ((1.0, -1.0, 2.0, -2.0), (8 / 12, -8 / 12, -1 / 12, 1 / 12))}


def _get(x, name):
    return x[name] if isinstance(x, Mapping) else getattr(x, name)


def _shifted(x, name, h):
    """`x` with its component `name` moved by `h` (a dict key or a field of an `eqx.Module`)."""
    if isinstance(x, Mapping):
        return {**x, name: x[name] + h}
    return eqx.tree_at(lambda t: getattr(t, name), x, getattr(x, name) + h)


def _along(x, d, h):
    return jax.tree.map(lambda a, b: a + h * b, x, d)


def _central(f, step_fn, eps, order):
    offsets, weights = _STENCILS[order]
    return sum(w * float(f(step_fn(o * eps))) for o, w in zip(offsets, weights)) / eps


def fd_check(f: Callable, x, direction=None, *, eps, rtol: float, atol: float = 0.0, derivative=None,
             order: int = 2, names=None) -> dict:
    """Check the derivative of the scalar function `f` at `x` against a central difference.

    **Main arguments:**

    - `f`: scalar function of `x` (anything `float()` accepts).
    - `x`: the point: a dict of scalars, an `eqx.Module` of scalar fields, or any pytree when `direction` is given.
    - `direction`: a pytree like `x`; the directional derivative along it is checked. `None`: each component
      named in `names` (default: the keys of `eps` if it is a dict, else every key/field of `x`).
    - `eps`: the difference step; a float, or `{name: step}` per component.
    - `rtol`: passes when `|analytic - fd| <= rtol |fd| + atol`, for every component.

    **Other arguments:**

    - `atol`: absolute slack (for derivatives that vanish).
    - `derivative`: the analytic derivative to test, when the caller has it already (a pytree like `x`, or the
      directional derivative as a number); default `jax.grad(f)(x)` (`jax.jvp` along `direction`).
    - `order`: 2 (three-point) or 4 (five-point) central difference.

    Returns `{name: (analytic, fd, relative error)}` (the key is `"direction"` along a direction) and asserts,
    naming the components that fail.
    """
    errors = {}
    if direction is not None:
        if derivative is None:
            derivative = jax.jvp(f, (x,), (direction,))[1]
        fd = _central(f, lambda h: _along(x, direction, h), eps, order)
        errors["direction"] = (float(derivative), fd)
    else:
        if names is None:
            names = list(eps) if isinstance(eps, Mapping) else (
                list(x) if isinstance(x, Mapping) else [k for k in vars(x) if jnp.ndim(getattr(x, k)) == 0])
        if derivative is None:
            derivative = jax.grad(f)(x)
        for name in names:
            h = eps[name] if isinstance(eps, Mapping) else eps
            fd = _central(f, lambda d, name=name: _shifted(x, name, d), h, order)
            errors[name] = (float(_get(derivative, name)), fd)
    out = {k: (a, fd, abs(a - fd) / max(abs(fd), 1e-300)) for k, (a, fd) in errors.items()}
    bad = {k: v for k, v in out.items() if not (np.isfinite(v[0]) and abs(v[0] - v[1]) <= rtol * abs(v[1]) + atol)}
    assert not bad, "derivative != central difference: " + ", ".join(
        f"{k}: analytic {a:.10e} fd {fd:.10e} rel {r:.2e}" for k, (a, fd, r) in bad.items())
    return out


def tree_allclose(a, b, rtol: float = 1e-12, atol: float = 0.0) -> bool:
    """True when `a` and `b` have the same tree structure and every pair of leaves is `np.allclose`."""
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    if ta != tb:
        return False
    return all(np.shape(x) == np.shape(y) and np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)
               for x, y in zip(la, lb))


@contextlib.contextmanager
def count_compiles():
    """Count the XLA compilations requested inside the block (a persistent-cache hit counts too: it is a
    program JAX did not find in memory). Yields a list that holds one entry per compilation once the block
    has run: `with count_compiles() as c: ...; assert len(c) == 0`."""
    import jax.monitoring
    from jax._src.dispatch import BACKEND_COMPILE_EVENT

    seen: list[str] = []

    def listener(event, duration, **kw):
        if event == BACKEND_COMPILE_EVENT:
            seen.append(kw.get("fun_name", "?"))

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield seen
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def primitive_counts(fn, *args) -> dict[str, int]:
    """`{primitive name: count}` over the jaxpr of `fn(*args)` (`eqx.filter_make_jaxpr`), sub-jaxprs included
    (loop bodies, branches, custom-derivative rules): what a compiled program holds, e.g. no `while`."""
    import collections

    counts: collections.Counter = collections.Counter()

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            counts[eqn.primitive.name] += 1
            for value in eqn.params.values():
                for sub in value if isinstance(value, (tuple, list)) else (value,):
                    inner = getattr(sub, "jaxpr", sub)  # a ClosedJaxpr or a Jaxpr
                    if hasattr(inner, "eqns"):
                        walk(inner)

    walk(eqx.filter_make_jaxpr(fn)(*args)[0].jaxpr)
    return dict(counts)


def assert_self_describing(path) -> None:
    """Every dataset of an rhjax result file (its metrics and fields) has a non-empty `description`, and a
    `units` attribute, where it has one, is not empty: the README's promise that the HDF5 describes itself."""
    import h5py

    missing, empty_units = [], []

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            if not str(obj.attrs.get("description", "")).strip():
                missing.append(name)
            if "units" in obj.attrs and not str(obj.attrs["units"]).strip():
                empty_units.append(name)

    with h5py.File(path, "r") as f:
        f.visititems(visit)
    assert not missing, f"{path}: datasets without a description: {missing}"
    assert not empty_units, f"{path}: datasets with an empty units attribute: {empty_units}"


def holds_host_callback(fn, *args) -> bool:
    """`fn(*args)`'s CPU program holds a host callback (`equinox.error_if`, `jax.pure_callback`): JAX then never
    writes it to its persistent compile cache. (The host sparse and band solves are custom calls on a CPU; their
    callbacks are the other platforms' branches, not in this program.)"""
    return "callback" in eqx.filter_jit(fn).lower(*args).as_text()
