"""Coupling strength for a radial pattern: the P_ratio a ROP-softened wall (coupled-soft, E_ratio 0.7) needs so
that the stress around the ROP patch becomes radial.

The chain auxin → ROP → wall (rhjax.coupled) gives the alignment a(P_ratio) about the patch the ROP model finds;
Newton on a(P) − level with the implicit end-to-end gradient da/dP (ROP custom_root + shell adjoint), safeguarded
by a bracket (bisection step when Newton leaves it). Level: "uniform" (the uniform wall's alignment on the same
annulus, default) or a number in [-1, 1] (the alignment's range). Writes coupling_strength.h5 and
coupling_strength.png.

A level that a(P) does not reach for P_ratio in the bracket [1, 4] has no root there: the search then ends at the
bracket's end, and is reported as `rhjax threshold` reports a missing root: `converged` false, `P_star` NaN in the
file (null on the RESULT line), a warning on stderr and exit status 1.

    python fits/coupling_strength.py [--quick] [--E-ratio 0.7] [--level uniform]
"""

import sys
import time
from pathlib import Path

import _fits_common as _common  # noqa: F401  (path, env, float64)
import numpy as np

from rhjax.coupled import CoupledParams, coupled_model
from rhjax.errors import ParameterError, check_real
from rhjax.io import atomic_h5
from rhjax.spec import specs

BRACKET = (1.0, 4.0)  # the pressure ratios searched
P0 = 1.5  # the first one
MAX_SOLVES = 30


def _level(text: str):
    """`--level`: "uniform" or a number in the alignment's range [-1, 1] (as `rhjax threshold --level`)."""
    if text == "uniform":
        return text
    try:
        value = float(text)
    except ValueError:
        raise ParameterError(f"parameter '--level' = {text!r}: must be 'uniform' or a number in [-1, 1]") from None
    return check_real("--level", value, -1.0, 1.0)


def _check_args(args) -> None:
    specs(CoupledParams)["E_ratio"].check("--E-ratio", args.E_ratio)
    _level(args.level)


def find_level(fg, level: float, *, bracket=BRACKET, P0: float = P0, max_solves: int = MAX_SOLVES, log=print):
    """Newton on `a(P) − level`, `fg(P) -> (a, da/dP, out)`, safeguarded by `bracket` (a bisection step where
    Newton leaves it; the bracket shrinks to the P with a < level below and a > level above).

    Returns `(P_star, converged, history, out)`: `history` the `(P, a, da/dP)` of each solve, `out` that of the
    last. Converged when |a − level| < 1e-8 at the last solve, whose P is then `P_star`; otherwise `P_star` is
    NaN: the search ended without a root (at the bracket's end when the level is not reached in it), and its
    last P is no threshold.
    """
    lo, hi = bracket
    P, hist = P0, []
    for it in range(max_solves):
        a, df, out = fg(P)
        f = a - level
        hist.append((P, a, df))
        log(f"  it {it}: P_ratio {P:.10f}  a {a:+.8f}  da/dP {df:+.6f}")
        if abs(f) < 1e-10:
            break
        if f < 0:
            lo = P
        else:
            hi = P
        Pn = P - f / df if df != 0 else 0.5 * (lo + hi)
        P = Pn if lo < Pn < hi else 0.5 * (lo + hi)
    converged = abs(hist[-1][1] - level) < 1e-8
    return (hist[-1][0] if converged else float("nan")), converged, hist, out


def main(argv=None) -> int:
    p = _common.parser(__doc__)
    p.add_argument("--E-ratio", type=float, default=0.7, help="patch / wall modulus where ROP is active")
    p.add_argument("--level", default="uniform", help="'uniform' or an alignment in [-1, 1]")
    p.add_check(_check_args)
    args = p.parse_args(argv)
    out = _common.out_dir(args)
    h, grading = (4.0, 2.0) if args.quick else (3.0, 1.5)
    t0 = time.perf_counter()
    model = coupled_model(h, grading)
    base = CoupledParams(E_ratio=args.E_ratio)
    a_uni = model.value_and_grad(base.replace(E_ratio=1.0, P_ratio=1.0))[0]
    level = a_uni if args.level == "uniform" else _level(args.level)
    print(f"wall mesh h={h}: {model.system.n_free} dofs; level {level:.6f} ({args.level})")

    def fg(P):
        a, g, o = model.value_and_grad(base.replace(P_ratio=P))
        return a, float(g.P_ratio), o

    P, converged, hist, o = find_level(fg, level)
    residual = float(hist[-1][1] - level)
    wall = time.perf_counter() - t0
    ps = np.linspace(1.0, max(2.5, 1.2 * P) if converged else BRACKET[1], 7 if args.quick else 13)
    curve = np.array([model.value_and_grad(base.replace(P_ratio=float(x)))[0] for x in ps])
    path = out / "coupling_strength.h5"
    hist = np.array(hist)
    with atomic_h5(path) as f:
        f.attrs["kind"] = "coupling_strength"
        f.attrs["h"] = h
        f.attrs["E_ratio"] = args.E_ratio
        f.attrs["level"] = level
        f.attrs["level_kind"] = str(args.level)
        f.attrs["P_star"] = P
        f.attrs["converged"] = bool(converged)
        f.attrs["alignment_residual"] = residual
        f.attrs["patch_radius_um"] = float(o.radius)
        f.attrs["wall_time_s"] = wall
        f.create_dataset("newton/P_ratio", data=hist[:, 0])
        f.create_dataset("newton/alignment", data=hist[:, 1])
        f.create_dataset("newton/dalignment_dP", data=hist[:, 2])
        f.create_dataset("curve/P_ratio", data=ps)
        f.create_dataset("curve/alignment", data=curve)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    ax.plot(ps, curve, "o-", label=f"coupled, E_ratio {args.E_ratio:g}")
    ax.axhline(level, color="k", ls="--", lw=0.8, label=f"level ({args.level})")
    if converged:
        ax.plot([P], [level], "r*", ms=12, label=f"P* = {P:.4f}")
    else:
        ax.set_title(f"no P* in {BRACKET}: the level is not reached", fontsize=9)
    ax.set_xlabel("P_ratio (turgor where ROP is active / background)")
    ax.set_ylabel("radial alignment about the ROP patch")
    ax.legend(fontsize=8)
    fig.savefig(path.with_suffix(".png"), dpi=120)
    plt.close(fig)
    _common.report({"P_star": P if converged else None, "level": level, "iterations": len(hist),
                    "converged": converged, "alignment_residual": residual, "wall_time_s": wall, "h5": str(path)})
    if not converged:
        print(f"{Path(__file__).name}: warning: no threshold pressure ratio found in {BRACKET} for level "
              f"{level:.6g} (|a − level| = {abs(residual):.3g} after {len(hist)} solves): P_star is NaN in {path}",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
