"""Threshold search: where the stress around the patch turns radial (design.md §3, paper Fig 4B/4D).

For a softened patch (E ratio < 1) the radial alignment `a(E_ratio, P_ratio)` (`rhjax.analysis.alignment`) grows with
the pressure ratio; the *threshold* P* is the root of `a(E_ratio, P) = level`. The level is `0` (isotropic) by
default, or `"uniform"`: the alignment of the uniform wall (E ratio = P ratio = 1) on the same mesh, since a
clamped square is slightly anisotropic around its centre even then.

**Gradient search** (`threshold_pressure`): safeguarded Newton on the scalar, each iterate one forward Newton
solve plus one adjoint solve (`WallModel.alignment_and_grad`) giving `a` and `∂a/∂P` (implicit function
theorem). Steps are limited to a factor 2 in P; once a sign change is seen the root is bracketed and any step
leaving the bracket is replaced by bisection. Stops when `|a − level| ≤ ftol` or the Newton step is `≤ xtol`.
Every solve is counted (`forward_solves`).

**Reference** (`bisection`): plain bisection on a bracket, one forward solve per halving, until the bracket is
`≤ xtol` wide.

**Curve** (`threshold_curve`): P*(E_ratio) continued from point to point. The predictor is the tangent of the
threshold curve, `dP*/dE = −(∂a/∂E)/(∂a/∂P)`, read off the gradient already computed at the previous root, and
the previous equilibrium warm-starts the shell Newton.

**Stiff patch alone** (`threshold_stiffness`): the E ratio at P ratio 1 where `a = level`, same search in E.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from .errors import ConvergenceError, ParameterError, check_bool, check_call, check_int, check_real
from .spec import specs

__all__ = ["ThresholdResult", "alignment_level", "bisection", "threshold_curve", "threshold_pressure",
           "threshold_stiffness"]


@dataclasses.dataclass
class ThresholdResult:
    """Result of a threshold search.

    - `value`: the root (P* for `threshold_pressure`/`bisection`, the E ratio for `threshold_stiffness`);
    - `variable`: `"P_ratio"` or `"E_ratio"`; `fixed`: the other ratio;
    - `level`: the alignment level (a number; `level_kind` says `"value"` or `"uniform"`);
    - `residual`: alignment − level at `value`; `slope`: ∂alignment/∂variable there (NaN for bisection);
    - `dvalue_dfixed`: slope of the threshold curve (−∂a/∂fixed / ∂a/∂variable; NaN for bisection);
    - `forward_solves`: shell equilibria computed (the uniform-level solve not included: `level_solves`);
    - `method`, `converged`, `history` (list of (x, a − level)), `wall_time` (s);
    - `best`: the point of least |a − level| the search tried, where `residual` is taken; the Newton searches'
      `value` is NaN when they did not converge (with `throw=False`), so that a bound a search stopped at is not
      read as a root; `bisection`'s is the midpoint of its last bracket, which holds a root.
    """

    value: float
    variable: str
    fixed: float
    level: float
    level_kind: str
    residual: float
    slope: float
    dvalue_dfixed: float
    forward_solves: int
    level_solves: int
    method: str
    converged: bool
    history: list
    wall_time: float
    best: float = float("nan")
    u: object = dataclasses.field(default=None, repr=False)
    tangent: object = dataclasses.field(default=None, repr=False)  # its last solve's `info.tangent`

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("u")
        d.pop("tangent")
        d["history"] = [list(map(float, h)) for h in self.history]
        return d


def alignment_level(model, level=0.0, theta=None):
    """`(level value, solves used)`: a number is returned as is; `"uniform"` solves the uniform wall."""
    if isinstance(level, str):
        if level != "uniform":
            raise ParameterError(f"parameter 'level' = {level!r}: must be a number or 'uniform'")
        theta = theta or model.params()
        a, _, _ = model.alignment_value(theta.replace(E_ratio=1.0, P_ratio=1.0))
        return a, 1
    return check_real("level", level, -1.0, 1.0), 0  # the alignment's own range (as the CLI's --level)


def _spec(theta, name):
    """The range of `name` declared by the model's parameter class (one range at every entry point)."""
    return specs(type(theta))[name]


def _safeguarded_newton(fg, x0, lo, hi, *, xtol, ftol, max_solves):
    """Root of f on [lo, hi] from x0; `fg(x) -> (f, f', aux)`. Returns (x, f, f', aux, n, ok, history)."""
    x = float(x0)
    blo = bhi = None  # bracket (x with f<0, x with f>0)
    hist = []
    n = 0
    best = None
    while n < max_solves:
        f, df, aux = fg(x)
        n += 1
        hist.append((x, f))
        if best is None or abs(f) < abs(best[1]):
            best = (x, f, df, aux)
        if f < 0:
            blo = x
        elif f > 0:
            bhi = x
        if abs(f) <= ftol:
            return x, f, df, aux, n, True, hist
        if math.isfinite(df) and df != 0.0:
            xn = x - f / df
        else:
            xn = float("nan")
        bracketed = blo is not None and bhi is not None
        if bracketed:
            a, b = min(blo, bhi), max(blo, bhi)
            if not (math.isfinite(xn) and a < xn < b):
                xn = 0.5 * (a + b)
            if b - a <= xtol:
                return x, f, df, aux, n, True, hist
        else:
            if not math.isfinite(xn):
                xn = x * (2.0 if f < 0 else 0.5)
            xn = min(max(xn, 0.5 * x, lo), 2.0 * x, hi)
            if xn == x:  # stuck at a bound without a sign change
                break
        if abs(xn - x) <= xtol:
            return x, f, df, aux, n, True, hist
        x = xn
    x, f, df, aux = best
    return x, f, df, aux, n, False, hist


P_BOUNDS = (0.6, 20.0)  # the pressure ratios a threshold search looks in (threshold_pressure's `bounds`)


def threshold_pressure(E_ratio, *, model, level=0.0, P0: float = 2.0, theta=None, u0=None, tangent0=None,
                       xtol: float = 1e-9, ftol: float = 1e-11, max_solves: int = 30,
                       bounds=P_BOUNDS, throw: bool = True) -> ThresholdResult:
    """Pressure ratio P* with `alignment(E_ratio, P*) = level`, by safeguarded Newton with implicit gradients.

    **Main arguments:**

    - `E_ratio`: patch / background modulus.
    - `model`: a `rhjax.wall.WallModel` (mesh, ratio semantics).
    - `level`: a number (default 0) or `"uniform"` (module docstring).

    **Other arguments:**

    - `P0`: starting pressure ratio; `u0`: starting displacement (warm start), `tangent0` its tangent
      (`ThresholdResult.tangent` of a nearby search: `rhjax.wall.solve`). Each solve of the search starts from
      the previous one's solution and tangent.
    - `theta`: `WallParams` for the other parameters (default `model.params()`).
    - `xtol`, `ftol`: stop on a step/bracket ≤ xtol or |a − level| ≤ ftol; `max_solves`: budget.
    - `bounds`: search interval of the pressure ratio; `throw`: raise `ConvergenceError` if not found.
    """
    from .wall import WallModel, WallParams  # noqa: PLC0415 - the wall is imported by what uses it

    check_call("threshold_pressure", model=(model, WallModel), theta=(theta, (WallParams, type(None))))
    theta = theta or model.params()
    E_ratio = float(_spec(theta, "E_ratio").check("E_ratio", E_ratio))
    if tangent0 is not None and u0 is None:  # a tangent is the one at u0: alone it was dropped without a word
        raise ParameterError("threshold_pressure: parameter 'tangent0' is the tangent at 'u0': give u0 too")
    return _threshold(model, theta, level, "P_ratio", "E_ratio", E_ratio, P0, bounds, (u0, tangent0), xtol, ftol,
                      max_solves, throw, lambda n, f: f"no threshold pressure ratio found for E_ratio={E_ratio:g} in {bounds} "
                                          f"after {n} solves (best |a − level| = {abs(f):.3g})")


def threshold_stiffness(*, model, level=0.0, E0: float = 1.5, P_ratio: float = 1.0, theta=None, xtol: float = 1e-9,
                        ftol: float = 1e-11, max_solves: int = 30, bounds=(1.0, 20.0), throw: bool = True):
    """E ratio at which a patch of pressure ratio `P_ratio` (default 1: stiffened patch alone) reaches `level`."""
    from .wall import WallModel, WallParams  # noqa: PLC0415

    check_call("threshold_stiffness", model=(model, WallModel), theta=(theta, (WallParams, type(None))))
    P_ratio = float(_spec(theta or model.params(), "P_ratio").check("P_ratio", P_ratio))
    return _threshold(model, theta, level, "E_ratio", "P_ratio", P_ratio, E0, bounds, (None, None), xtol, ftol,
                      max_solves, throw, lambda n, f: f"no E ratio in {bounds} turns the stress radial at P_ratio={P_ratio:g} "
                                          f"(best |a − level| = {abs(f):.3g} after {n} solves)")


def _check_search(start_name: str, start, bounds, xtol, ftol, max_solves, bounds_name: str = "bounds"):
    """The search settings, checked before any solve: `(start, (lo, hi), xtol, ftol, max_solves)`."""
    try:
        pair = np.asarray(bounds, float)
    except (TypeError, ValueError):
        pair = None
    if pair is None or pair.shape != (2,):
        raise ParameterError(f"parameter '{bounds_name}' = {bounds!r}: must be a pair (lo, hi) of finite reals")
    lo, hi = (check_real(f"{bounds_name}[{k}]", b) for k, b in enumerate(pair))
    if not lo < hi:
        raise ParameterError(f"parameter '{bounds_name}' = {(lo, hi)}: must be ordered, lo < hi")
    if start is not None:
        start = check_real(start_name, start, lo, hi)
    xtol = check_real("xtol", xtol, 0.0)
    ftol = check_real("ftol", ftol, 0.0)  # None passed here and failed at the first comparison (found by probing)
    return start, (lo, hi), xtol, ftol, check_int("max_solves", max_solves, 1)


def _check_bounds(theta, variable, bounds, name: str = "bounds"):
    """Both ends of the search interval within the variable's range, so that a search is refused before its
    first solve instead of failing at the end it reaches (`E_ratio` = 1024 mid-search; found by probing). (A
    load ≤ 0 at one end is not refused here: a search may never go there.)"""
    for end in bounds:
        try:
            _spec(theta, variable).check(variable, end)
        except ParameterError as exc:
            raise ParameterError(f"parameter '{name}' = {tuple(bounds)}: {exc}") from None


def _threshold(model, theta, level, variable, fixed_name, fixed_value, start, bounds, warm, xtol, ftol, max_solves,
               throw, failure):
    """Safeguarded Newton on `alignment(variable; fixed) = level` with implicit gradients, each solve started
    from the previous one's solution and tangent (`warm = (u0, tangent0)` for the first)."""
    start, bounds, xtol, ftol, max_solves = _check_search({"P_ratio": "P0", "E_ratio": "E0"}[variable], start, bounds,
                                                          xtol, ftol, max_solves)
    throw = check_bool("throw", throw)  # "no" is truthy
    t0 = time.perf_counter()
    theta = theta or model.params()
    _check_bounds(theta, variable, bounds)
    lev, nlev = alignment_level(model, level, theta)
    state = dict(zip(("u", "tangent"), warm))

    def fg(v):
        th = theta.replace(**{variable: v, fixed_name: fixed_value})
        a, g, u, info = model.alignment_and_grad(th, state["u"], tangent0=state["tangent"])
        state["u"], state["tangent"] = u, info.tangent
        return a - lev, float(getattr(g, variable)), (float(getattr(g, fixed_name)), u, info.tangent)

    x, f, df, aux, n, ok, hist = _safeguarded_newton(fg, start, bounds[0], bounds[1], xtol=xtol, ftol=ftol,
                                                     max_solves=max_solves)
    if throw and not ok:
        raise ConvergenceError(failure(n, f), iterations=n, residual=abs(f))
    return ThresholdResult(value=x if ok else float("nan"), variable=variable, fixed=fixed_value, level=lev,
                           level_kind="uniform" if isinstance(level, str) else "value", residual=f, slope=df,
                           dvalue_dfixed=-aux[0] / df if df else float("nan"), forward_solves=n, level_solves=nlev,
                           method="newton", converged=ok, history=hist, wall_time=time.perf_counter() - t0, u=aux[1],
                           tangent=aux[2], best=x)


def bisection(E_ratio, *, model, level=0.0, bracket=(1.0, 4.0), theta=None, xtol: float = 1e-9,
              max_solves: int = 80) -> ThresholdResult:
    """Reference threshold P* by bisection on `bracket` (forward solves only). Raises `ParameterError` if the
    bracket holds no sign change."""
    from .wall import WallModel, WallParams  # noqa: PLC0415

    check_call("bisection", model=(model, WallModel), theta=(theta, (WallParams, type(None))))
    E_ratio = float(_spec(theta or model.params(), "E_ratio").check("E_ratio", E_ratio))
    _, bracket, xtol, _, max_solves = _check_search("", None, bracket, xtol, 0.0, max_solves, "bracket")  # no f-test
    t0 = time.perf_counter()
    theta = theta or model.params()
    _check_bounds(theta, "P_ratio", bracket, "bracket")
    lev, nlev = alignment_level(model, level, theta)
    hist = []

    def f(P):
        a, _, _ = model.alignment_value(theta.replace(E_ratio=float(E_ratio), P_ratio=P))
        hist.append((P, a - lev))
        return a - lev

    lo, hi = map(float, bracket)
    flo, fhi = f(lo), f(hi)
    if flo * fhi > 0:
        raise ParameterError(f"bracket {bracket} holds no sign change of alignment − level ({flo:.3g}, {fhi:.3g})")
    while hi - lo > xtol and len(hist) < max_solves:
        mid = 0.5 * (lo + hi)
        fm = f(mid)
        if fm == 0.0:
            lo = hi = mid
            break
        if (fm < 0) == (flo < 0):
            lo, flo = mid, fm
        else:
            hi, fhi = mid, fm
    x = 0.5 * (lo + hi)
    return ThresholdResult(value=x, variable="P_ratio", fixed=float(E_ratio), level=lev,
                           level_kind="uniform" if isinstance(level, str) else "value",
                           residual=min(hist, key=lambda h: abs(h[1]))[1], slope=float("nan"),
                           dvalue_dfixed=float("nan"), forward_solves=len(hist), level_solves=nlev,
                           method="bisection", converged=hi - lo <= xtol, history=hist,
                           wall_time=time.perf_counter() - t0, best=min(hist, key=lambda h: abs(h[1]))[0])


def threshold_curve(E_ratios, *, model, level=0.0, P0: float = 2.0, theta=None, xtol: float = 1e-9,
                    ftol: float = 1e-11, progress: bool = False, throw: bool = False):
    """The trade-off curve: the threshold pressure ratio P*(E_ratio) over `E_ratios`, each search started from
    the previous point's root by the tangent predictor (module docstring).

    **Main arguments:**

    - `E_ratios`: a non-empty 1-D sequence of patch / background moduli, each in `E_ratio`'s range.
    - `model`: a `rhjax.wall.WallModel` (`rhjax.wall_model(h=...)`).
    - `level`: the alignment that defines the threshold: a number (default 0) or `"uniform"` (the uniform
      wall's alignment, module docstring).

    **Other arguments:**

    - `P0`: the first point's starting pressure ratio (later points start from the predictor).
    - `theta`: `WallParams` for the other parameters (default `model.params()`).
    - `xtol`, `ftol`: each search stops on a step/bracket ≤ `xtol` or |a − level| ≤ `ftol` (as
      `threshold_pressure`).
    - `progress`: a progress bar on stderr; `throw`: raise `ConvergenceError` at the first point without a root
      (default: that point stays NaN, `converged` False).

    **Returns:** a dict of arrays `E_ratio`, `P_star`, `residual`, `slope` (∂a/∂P at P*), `dP_dE`,
    `forward_solves`, `converged`, and scalars `level`, `level_solves`, `wall_time`.
    """
    from .wall import WallModel, WallParams  # noqa: PLC0415

    check_call("threshold_curve", model=(model, WallModel), theta=(theta, (WallParams, type(None))))
    progress, throw = check_bool("progress", progress), check_bool("throw", throw)
    t0 = time.perf_counter()
    try:
        E = np.asarray(E_ratios, float)
    except (TypeError, ValueError):
        E = None
    if E is None or E.ndim != 1 or E.size == 0:
        raise ParameterError(f"parameter 'E_ratios' = {E_ratios!r}: must be a non-empty 1-D sequence of reals")
    theta = theta or model.params()
    for i, e in enumerate(E):  # named by its place (it said 'E_ratio', found by probing)
        _spec(theta, "E_ratio").check(f"E_ratios[{i}]", float(e))
    lev, nlev = alignment_level(model, level, theta)
    out = {k: np.full(E.size, np.nan) for k in ("P_star", "residual", "slope", "dP_dE")}
    solves = np.zeros(E.size, int)
    conv = np.zeros(E.size, bool)
    P, u, tangent, prev = P0, None, None, None
    for i, e in enumerate(E):
        if prev is not None and np.isfinite(prev.dvalue_dfixed):
            P = prev.value + prev.dvalue_dfixed * (e - prev.fixed)
            P = min(max(P, 0.5 * prev.value, P_BOUNDS[0]), 2.0 * prev.value, P_BOUNDS[1])  # inside the search's bounds
        try:
            r = threshold_pressure(e, model=model, level=lev, P0=P, theta=theta, u0=u, tangent0=tangent, xtol=xtol,
                                   ftol=ftol, throw=throw)
        except ConvergenceError:
            if throw:
                raise
            continue
        solves[i], conv[i] = r.forward_solves, r.converged
        if r.converged:  # unconverged points (no root in the bounds) stay NaN
            out["P_star"][i], out["residual"][i], out["slope"][i], out["dP_dE"][i] = (
                r.value, r.residual, r.slope, r.dvalue_dfixed)
            prev, u, tangent = r, r.u, r.tangent
        if progress:  # a point without a root says so (it printed the search's last value as P*)
            found = f"P* = {r.value:.8g}" if r.converged else "no root (not converged)"
            print(f"  E_ratio {e:.4g}: {found}  ({r.forward_solves} solves, |res| {abs(r.residual):.1e})")
    return dict(E_ratio=E, **out, forward_solves=solves, converged=conv, level=lev, level_solves=nlev,
                wall_time=time.perf_counter() - t0)
