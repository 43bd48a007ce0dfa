"""Classical RK4 pieces shared by the auxin and ROP equations: one step, a run to steady state, the
step-size check and the same scheme as a diffrax solver.

**Steady-state criterion**: the relative residual `max_i |f_i(y)| / max_i |y_i|` (over every leaf of
the state pytree; units 1/s). `rk4_until_steady` stops when it is `≤ tol`.

**Stability**: classical RK4 is stable on the negative real axis for `dt·λ ≤ 2.785` (`RK4_STABILITY`:
`|1 + z + z²/2 + z³/6 + z⁴/24| ≤ 1`), so a step beyond `2.785/λ_max` of the Jacobian diverges.
"""

from __future__ import annotations

from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import StabilityError, check_real

__all__ = ["RK4", "RK4_STABILITY", "AdaptiveOneStep", "check_rk4_step", "max_abs", "relative_residual", "rk4_step",
           "rk4_until_steady"]

RK4_STABILITY = 2.785  # real-axis stability limit of classical RK4: |1 + z + z²/2 + z³/6 + z⁴/24| ≤ 1


def max_abs(tree) -> jax.Array:
    """`max |x|` over every leaf of a pytree."""
    return jnp.max(jnp.stack([jnp.max(jnp.abs(x)) for x in jax.tree_util.tree_leaves(tree)]))


def relative_residual(fy, y) -> jax.Array:
    """The steady-state residual `max|f(y)| / max|y|` of the module docstring, from `fy = f(y)`."""
    return max_abs(fy) / max_abs(y)


def check_rk4_step(dt, lam: float, what: str) -> float:
    """The RK4 step for a system whose Jacobian has spectral radius ≤ `lam`.

    `dt=None` gives 0.8× the stability limit `RK4_STABILITY / lam`; a given `dt` beyond the limit raises
    `StabilityError` naming `what` (the system) and the limit.
    """
    if not (np.isfinite(lam) and lam > 0):  # an overflowing state or rate (a NaN limit ran to a NaN state) or none
        raise StabilityError(f"RK4 has no stable step for {what}: the Jacobian's spectral radius at the start is "
                             f"{lam:g} (the state or its rates overflow: parameters or initial state far outside the "
                             f"model's range?)")
    limit = RK4_STABILITY / lam
    if dt is None:
        return 0.8 * limit
    dt = check_real("dt", dt, 0.0, lo_open=True)
    if dt > limit:
        raise StabilityError(
            f"RK4 step dt={dt:g} is beyond the stability limit dt·λ_max ≤ {RK4_STABILITY} of {what}: "
            f"λ_max = {lam:.4g}, so dt must be ≤ {limit:.4g} (dt·λ_max = {dt * lam:.3g})"
        )
    return dt


def rk4_step(f, y, dt):
    """One classical RK4 step of the autonomous `dy/dt = f(y)` (y any pytree)."""
    add = lambda u, *vs: jax.tree_util.tree_map(lambda u0, *w: u0 + sum(w), u, *vs)  # noqa: E731
    sc = lambda s, v: jax.tree_util.tree_map(lambda w: s * w, v)  # noqa: E731
    k1 = f(y)
    k2 = f(add(y, sc(dt / 2, k1)))
    k3 = f(add(y, sc(dt / 2, k2)))
    k4 = f(add(y, sc(dt, k3)))
    return add(y, sc(dt / 6, k1), sc(dt / 3, k2), sc(dt / 3, k3), sc(dt / 6, k4))


def rk4_until_steady(f, y0, dt, tol, t_max, check_every: int, residual=relative_residual):
    """Fixed-step RK4 from `y0` until `residual ≤ tol` (default `relative_residual`; tested every `check_every`
    steps) or `t_max` (`⌈t_max / dt⌉` steps at most).

    **Main arguments:**

    - `f`: the autonomous vector field `f(y)`; pass a `jax.tree_util.Partial` (or an `eqx.Module`) whose
      data are arrays, so that the loop compiles once per shape, not once per call.
    - `y0`: initial state (pytree of arrays).
    - `dt`, `tol`, `t_max`: step, residual tolerance and time limit (traced: new values compile nothing).

    **Other arguments:**

    - `check_every`: steps between two residual tests (static).
    - `residual`: `(f(y), y) -> scalar` tested against `tol` (static; default `relative_residual`; a batch
      passes its worst member's).

    **Returns:** `(y, t, residual, steps)`; a NaN residual also stops the loop.
    """
    # arrays before the jit boundary: equinox would make Python floats static (one compile per value)
    dt, tol, t_max = (jnp.asarray(v, dtype=float) for v in (dt, tol, t_max))
    return _rk4_until_steady(f, y0, dt, tol, t_max, check_every, residual)


@eqx.filter_jit
def _rk4_until_steady(f, y0, dt, tol, t_max, check_every, residual):
    max_steps = jnp.ceil(t_max / dt)

    def cond(c):
        _, n, res = c
        return (res > tol) & (n < max_steps)  # a NaN residual also stops the loop

    def body(c):
        y, n, _ = c
        # the last chunk stops at t_max: a chunk of `check_every` steps past it would overshoot the limit by up
        # to check_every − 1 steps (with check_every = 10¹² a run of 5 s never ended)
        m = jnp.minimum(check_every, max_steps - n)
        y = jax.lax.fori_loop(0, m.astype(jnp.int64), lambda _, u: rk4_step(f, u, dt), y)
        return y, n + m, residual(f(y), y)

    y, n, res = jax.lax.while_loop(cond, body, (y0, jnp.asarray(0.0), residual(f(y0), y0)))
    return y, n * dt, res, n


_rk4_tableau = diffrax.ButcherTableau(
    c=np.array([0.5, 0.5, 1.0]),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    b_error=np.zeros(4),  # no embedded method: use only with a constant step
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
)


class RK4(diffrax.AbstractERK):
    """Classical 4th-order Runge–Kutta as a diffrax solver (diffrax 0.7 has none). Constant step sizes only."""

    tableau: ClassVar[diffrax.ButcherTableau] = _rk4_tableau
    interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        return 4


class AdaptiveOneStep(diffrax.AbstractSolver):
    """What the adaptive one-step solvers of `rhjax.rop` (`ETDRK4`, `Rodas4`) share: order 4 with an embedded
    error estimate of order 3 (for diffrax's step-size controllers), no solver state carried between steps, and
    linear interpolation between step ends (the ROP solves save only the end state)."""

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation

    def order(self, terms):
        return 4

    def error_order(self, terms):
        return 3

    def init(self, terms, t0, t1, y0, args):
        return None
