"""`rhjax threshold` and `rhjax scan`: threshold pressure ratios and (E ratio × P ratio) alignment scans.

Registered into the main parser by `rhjax.cli._register_extra_commands` through `register(subparsers)`.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from .errors import ParameterError

MESH_HELP = "patch mesh size h (µm, default %(default)s; smaller is finer and slower: h=1 ≈ 7k dofs)"


def parse_range(text: str, name: str) -> np.ndarray:
    """`a:b:n` → `np.linspace(a, b, n)`; a single number → one value. Raises `ParameterError` otherwise."""
    parts = str(text).split(":")
    try:
        if len(parts) == 1:
            vals = np.array([float(parts[0])])
        elif len(parts) == 3:
            a, b, n = float(parts[0]), float(parts[1]), int(parts[2])
            if n < 1:
                raise ValueError
            vals = np.linspace(a, b, n)
        else:
            raise ValueError
    except ValueError:
        raise ParameterError(f"--{name} {text!r}: expected a:b:n (start, stop, number of points ≥ 1) or a number") from None
    if not np.all(np.isfinite(vals)) or np.any(vals <= 0):
        raise ParameterError(f"--{name} {text!r}: ratios must be finite and > 0")
    return vals


def _level(text: str):
    if text == "uniform":
        return "uniform"
    try:
        return float(text)
    except ValueError:
        raise ParameterError(f"--level {text!r}: must be a number or 'uniform'") from None


def _model(args):
    from .wall import wall_model

    return wall_model(h=float(args.h), radius=float(args.radius))


def _cmd_threshold(args) -> int:
    from .threshold import threshold_pressure

    e_ratios = parse_range(args.e_ratio, "e-ratio")
    level = _level(args.level)
    model = _model(args)
    base = model.params(E=args.E, turgor=args.turgor)
    rows = []
    for e in e_ratios:
        r = threshold_pressure(float(e), model=model, level=level, P0=args.p0, theta=base)
        rows.append({"E_ratio": float(e), "P_star": r.value, "level": r.level, "level_kind": r.level_kind,
                     "alignment_residual": r.residual, "dalignment_dP": r.slope, "dPstar_dE": r.dvalue_dfixed,
                     "forward_solves": r.forward_solves, "level_solves": r.level_solves, "converged": r.converged,
                     "h": float(args.h), "n_free_dofs": int(model.system.n_free), "ratio_of": model.ratio_of})
    if args.json:
        print(json.dumps(rows[0] if len(rows) == 1 else rows))
    else:
        print(f"threshold pressure ratio (patch/background turgor) where radial alignment = {rows[0]['level']:.6g}"
              f" ({rows[0]['level_kind']}); mesh h={args.h:g}, {model.system.n_free} dofs")
        for row in rows:
            print(f"  E_ratio {row['E_ratio']:.4g}:  P* = {row['P_star']:.8g}   dP*/dE = {row['dPstar_dE']:.4g}"
                  f"   ({row['forward_solves']} solves)")
    return 0


def _cmd_scan(args) -> int:
    from .wall import shell_point_fn
    from .scan import run_scan

    axes = {"E_ratio": parse_range(args.e_ratio, "e-ratio"), "P_ratio": parse_range(args.p_ratio, "p-ratio")}
    model = _model(args)
    base = model.params(E=args.E, turgor=args.turgor)
    for e in axes["E_ratio"]:
        for p in axes["P_ratio"]:
            model.validate(base.replace(E_ratio=float(e), P_ratio=float(p)))
    attrs = {"h": float(args.h), "radius": float(args.radius), "E_MPa": float(args.E), "turgor_MPa": float(args.turgor),
             "ratio_of": model.ratio_of, "n_free_dofs": int(model.system.n_free)}
    out = run_scan("shell_alignment", shell_point_fn(model, base), axes, args.out, batch_size=args.batch_size,
                   progress=not args.no_progress, attrs=attrs)
    bad = int(np.sum(out["converged"] < 1))
    summary = {"out": str(args.out), "points": int(out["done"].size), "not_converged": bad,
               "alignment_min": float(np.nanmin(out["alignment"])), "alignment_max": float(np.nanmax(out["alignment"]))}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"wrote {args.out}: {summary['points']} points, alignment in "
              f"[{summary['alignment_min']:.4g}, {summary['alignment_max']:.4g}], {bad} not converged")
    return 1 if bad else 0


def _common(p):
    p.add_argument("--h", type=float, default=2.5, help=MESH_HELP)
    p.add_argument("--radius", type=float, default=2.5, help="patch radius R (µm, default %(default)s)")
    p.add_argument("--E", type=float, default=100.0, help="background modulus (MPa, default %(default)s)")
    p.add_argument("--turgor", type=float, default=0.2,
                   help="background turgor (MPa, default %(default)s; the load is turgor − 1 atm)")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")


def register(sub) -> None:
    """Add the `threshold` and `scan` subcommands to the `rhjax` parser."""
    import argparse

    p = sub.add_parser(
        "threshold", help="pressure ratio P* at which the stress around a patch turns radial",
        description="Find the patch/background turgor ratio P* where the radial alignment of the wall stress "
                    "just outside the patch (area mean of (σrr−σθθ)/(σrr+σθθ) over R ≤ r ≤ 1.5R) equals a level, "
                    "for a patch of modulus E_ratio × E. Safeguarded Newton with implicit gradients; the number "
                    "of forward shell solves is reported.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  rhjax threshold --e-ratio 0.7\n  rhjax threshold --e-ratio 0.5:1.0:6 --level uniform --json")
    p.add_argument("--e-ratio", required=True, metavar="X|a:b:n", help="patch/background modulus ratio (or a range)")
    p.add_argument("--level", default="0", metavar="L|uniform",
                   help="alignment level (default 0 = isotropic; 'uniform' = the uniform wall's value)")
    p.add_argument("--p0", type=float, default=2.0, help="starting pressure ratio (default %(default)s)")
    _common(p)
    p.set_defaults(func=_cmd_threshold)

    p = sub.add_parser(
        "scan", help="radial alignment on an (E ratio × pressure ratio) grid, to HDF5 (resumable)",
        description="Evaluate the radial alignment of the shell equilibrium on the grid E_ratio × P_ratio, in "
                    "vmapped batches compiled once (sharded over all JAX devices), streamed to an HDF5 file "
                    "after every batch; rerunning the same command resumes a killed scan.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example:\n  rhjax scan --e-ratio 0.5:1.0:6 --p-ratio 1:3:5 --out scan.h5 --h 2.5")
    p.add_argument("--e-ratio", required=True, metavar="a:b:n", help="E ratios: linspace(a, b, n)")
    p.add_argument("--p-ratio", required=True, metavar="a:b:n", help="pressure (turgor) ratios: linspace(a, b, n)")
    p.add_argument("--out", required=True, metavar="FILE.h5", help="output HDF5 file (resumed if it exists)")
    p.add_argument("--batch-size", type=int, default=8, help="points per compiled batch (default %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _common(p)
    p.set_defaults(func=_cmd_scan)


if __name__ == "__main__":  # pragma: no cover
    from .cli import main

    sys.exit(main(["threshold", *sys.argv[1:]]))
