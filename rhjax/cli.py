"""The `rhjax` command line: every subcommand, registered here.

`scenes`, `run`, `reproduce`, `export` drive the scenes and their files; `threshold` and `scan` drive the
wall model (`rhjax.wall`) directly. Every option that is a model parameter is parsed and range-checked by
that parameter's `ParamSpec` (the one the scenes and the Python API use), so one parameter has one range
at every entry point. Models are imported only by the command that needs them.

Exit status: 0 on success, 1 when a scan finished with points that did not converge, 2 on bad input or
any other `rhjax` error (one line on stderr, no traceback), 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from pathlib import Path

import numpy as np

from .errors import ParameterError, RhjaxError, check_int, check_real

DESCRIPTION = """\
rhjax: differentiable simulator of root-hair initiation (after Krupinski et al. 2016,
Front. Plant Sci. 7:1560). Two models: auxin-driven ROP patterning on the outer membrane of a
root epidermal cell, and the outer cell wall as a St Venant-Kirchhoff shell under turgor.

examples:
  rhjax scenes                         list the scenes (one per paper panel, and more)
  rhjax run fig2a                      run a scene, write fig2a.h5 and fig2a.png
  rhjax run fig2d --set t=0.14 --json  override a parameter, print metrics as JSON
  rhjax reproduce --quick              every paper figure, HDF5 files and report.md in out/
  rhjax threshold --e-ratio 0.7        pressure ratio at which a soft patch's stress turns radial
  rhjax scan --e-ratio 0.5:1:6 --p-ratio 1:3:5 --out scan.h5   resumable (E ratio x P ratio) scan
  rhjax export fig3b.h5                meshes and fields for ParaView
"""

#: Largest number of points of one `a:b:n` range (a grid is their product).
MAX_RANGE_POINTS = 100_000


# ---------------------------------------------------------------------------------------------- scenes, run


def _warn(message: str) -> None:
    print(f"rhjax: warning: {message}", file=sys.stderr)


def _cmd_scenes(args) -> int:
    from .scenes.registry import SCENES

    width = max(len(n) for n in SCENES)
    for name, scene in SCENES.items():
        print(f"{name:<{width}}  [{scene.kind}]  {scene.summary}")
    return 0


def _cmd_run(args) -> int:
    from .io import check_result_path, check_writable, exclusive
    from .scenes.registry import get_scene
    from .scenes.result import SceneResult
    from .scenes.run import run_scene

    from .resources import CostWarning, check_cost, progress
    from .scenes.cost import scene_cost

    scene = get_scene(args.scene)
    overrides = scene.parse_overrides(args.set or [])
    cost = check_cost(f"rhjax run {scene.name}", scene_cost(scene, scene.resolve(overrides, quick=args.quick)),
                      warn=_warn)
    # before the run, not after it; an empty --out is refused there, not taken for the default
    out = check_result_path(f"{scene.name}.h5" if args.out is None else args.out)
    if not args.no_figure:
        check_writable(SceneResult.figure_path(out))
    with exclusive(out):
        if not args.json:
            print(f"running {scene.name}: {scene.summary}", file=sys.stderr)
        with progress(cost.seconds, scene.name, enabled=not args.json), warnings.catch_warnings():
            warnings.simplefilter("ignore", CostWarning)  # already said above, as the command line says things
            result = run_scene(scene.name, overrides, quick=args.quick)
        result.save(out, figure=not args.no_figure)
    if args.json:
        _print_json(result.metrics)
    else:
        print(f"{scene.name}  ({scene.kind}{', quick' if args.quick else ''})")
        for k, v in result.metrics.items():
            unit = result.units.get(k, "")
            print(f"  {k:<28} {v:.6g} {unit}")
        print(f"wrote {out}" + ("" if args.no_figure else f" and {SceneResult.figure_path(out)}"))
    if result.metrics.get("converged", 1.0) < 1.0:
        print(f"rhjax: error: {scene.name} did not converge: {result.warning or 'see the metrics'} "
              f"(the state reached is in {out}, for inspection)", file=sys.stderr)
        return 1
    return 0


def _cmd_reproduce(args) -> int:
    from .reproduce import reproduce

    report = reproduce(args.out, quick=args.quick, progress=not args.no_progress, helpers=args.helpers)
    print(report.read_text())
    print(f"wrote {report} and the figures next to it")
    return 0


def _cmd_export(args) -> int:
    from .export import export_paraview

    for path in export_paraview(args.file, args.out):
        print(f"wrote {path}")
    return 0


# ------------------------------------------------------------------------------------ threshold, scan


def _spec(name: str):
    """The `ParamSpec` of a wall parameter or setting (the one the shell scenes use)."""
    from .scenes.registry import kind_specs

    return kind_specs("shell")[name]


def _wall() -> dict:
    """The wall `threshold` and `scan` build: the shell scenes' default square wall (side and grading)."""
    return {"size": _spec("size").default, "grading": _spec("grading").default}


def _option_spec(name: str, dest: str | None = None):
    """The one spec that checks an option: the wall parameter's `name`, narrowed where the command allows less, so
    that an option has one range in every message (found by probing: `--p0 0` was refused with [0.001, 1000] and
    `--p0 100` with [0.6, 20], `--h 0` with [0.05, 10] and `--h 7` with the mesh's (0, 5]). `--h`: the edges of
    this wall's mesh (`wall_h_spec`); `--p0`: inside the threshold search's bounds (`rhjax.threshold.P_BOUNDS`)."""
    import dataclasses

    from .scenes.registry import wall_h_spec

    if name == "h":
        return wall_h_spec(_wall()["size"])
    spec = _spec(name)
    if dest == "p0":
        from .threshold import P_BOUNDS

        return dataclasses.replace(spec, lo=max(spec.lo, P_BOUNDS[0]), hi=min(spec.hi, P_BOUNDS[1]))
    return spec


class _SpecDefault:
    """An option's default read from its spec only when shown by `--help`, so building the parser imports
    no model."""

    def __init__(self, name: str):
        self.name = name

    def __str__(self) -> str:
        return f"{_spec(self.name).default:g}"


def _print_json(obj) -> None:
    """`obj` as strict JSON on stdout: NaN and ±inf (a run without a ROP peak, a threshold without a root) become
    null, since `json.dumps` writes `NaN`, which strict JSON parsers refuse."""
    def strict(v):
        if isinstance(v, dict):
            return {k: strict(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [strict(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    print(json.dumps(strict(obj), allow_nan=False))


def _value(args, name: str, dest: str | None = None) -> float:
    """The option `dest` (default `name`) parsed and range-checked by its spec (`_option_spec`)."""
    v, spec = getattr(args, dest or name), _option_spec(name, dest)
    # the message names what the user typed: the option (`--p0`) where it differs from the spec's name
    return spec.default if isinstance(v, _SpecDefault) else spec.parse(
        name if dest is None else "--" + dest.replace("_", "-"), v)


def parse_range(text: str, name: str, spec=None, param: str = "") -> np.ndarray:
    """`a:b:n` → `np.linspace(a, b, n)`; a single number → one value. Raises `ParameterError` otherwise, and when a
    value is not finite and > 0 or, given the `ParamSpec` `spec` of the parameter `param`, outside its range (the
    message then names the parameter and the spec's range: the option's one range)."""
    parts = str(text).split(":")
    try:
        if "_" in text:  # float("1_0") is 10: not what anyone typing a ratio means
            raise ValueError
        if len(parts) == 1:
            vals = np.array([float(parts[0])])
        elif len(parts) == 3:
            a, b, n = float(parts[0]), float(parts[1]), int(parts[2])
            if not 1 <= n <= MAX_RANGE_POINTS:
                raise ValueError
            vals = np.linspace(a, b, n)
        else:
            raise ValueError
    except ValueError:
        raise ParameterError(f"--{name} {text!r}: expected a:b:n (start, stop, 1 ≤ n ≤ {MAX_RANGE_POINTS} points) "
                             "or a number") from None
    if spec is not None:
        for v in (vals[0], vals[-1]):  # linspace: the ends decide (a NaN end is refused as not finite)
            spec.check(param, float(v))
    elif not np.all(np.isfinite(vals)) or np.any(vals <= 0):
        raise ParameterError(f"--{name} {text!r}: ratios must be finite and > 0")
    return vals


def _ratios(args, name: str, dest: str) -> np.ndarray:
    """A range option whose every value is checked by the spec of `name` only: an E or P ratio of 0 or -1 was
    refused as "ratios must be > 0", one of 1e-4 with the spec's [0.001, 1000] (two ranges for one option)."""
    return parse_range(getattr(args, dest), dest.replace("_", "-"), _option_spec(name), name)


def _level(text: str):
    if text == "uniform":
        return "uniform"
    try:
        value = float(text)
    except ValueError:
        raise ParameterError(f"--level {text!r}: must be a number or 'uniform'") from None
    return check_real("level", value, -1.0, 1.0)


def _model_and_base(args):
    """The wall model of the options (`--h`, `--radius`) and its parameters (`--E`, `--turgor`)."""
    from .wall import wall_model

    h, radius = _value(args, "h"), _value(args, "radius")
    E, turgor = _value(args, "E"), _value(args, "turgor")
    model = wall_model(h=h, radius=radius, **_wall())
    return model, model.params(E=E, turgor=turgor), dict(h=h, radius=radius, E=E, turgor=turgor)


def _cmd_threshold(args) -> int:
    from .threshold import threshold_pressure

    e_ratios = _ratios(args, "E_ratio", "e_ratio")
    level = _level(args.level)
    # inside the search's bounds, named as typed (the search itself names its argument 'P0'), before the mesh
    p0 = _value(args, "P_ratio", "p0")
    model, base, fixed = _model_and_base(args)
    rows = []
    for e in e_ratios:
        # a ratio without a root in the search's bounds (e.g. E_ratio 1 at level 0) is reported with the others
        # (converged false, exit status 1) instead of ending the command and losing the rest
        r = threshold_pressure(float(e), model=model, level=level, P0=p0, theta=base, throw=False)
        rows.append({"E_ratio": float(e), "P_star": r.value if r.converged else None, "level": r.level,
                     "level_kind": r.level_kind,
                     "alignment_residual": r.residual, "dalignment_dP": r.slope if r.converged else None,
                     "dPstar_dE": r.dvalue_dfixed if r.converged else None,
                     "forward_solves": r.forward_solves, "level_solves": r.level_solves, "converged": r.converged,
                     "h": fixed["h"], "n_free_dofs": int(model.system.n_free), "ratio_of": model.ratio_of})
    if args.json:
        _print_json(rows[0] if len(rows) == 1 else rows)
    else:
        print(f"threshold pressure ratio (patch/background turgor) where radial alignment = {rows[0]['level']:.6g}"
              f" ({rows[0]['level_kind']}); mesh h={fixed['h']:g}, {model.system.n_free} dofs")
        for row in rows:
            if row["converged"]:
                print(f"  E_ratio {row['E_ratio']:.4g}:  P* = {row['P_star']:.8g}   dP*/dE = {row['dPstar_dE']:.4g}"
                      f"   ({row['forward_solves']} solves)")
            else:
                print(f"  E_ratio {row['E_ratio']:.4g}:  no threshold in the search's bounds (best |a − level| = "
                      f"{abs(row['alignment_residual']):.3g} after {row['forward_solves']} solves)")
    missed = [row["E_ratio"] for row in rows if not row["converged"]]
    if missed:
        print(f"rhjax: warning: no threshold pressure ratio found for E_ratio {', '.join(f'{e:g}' for e in missed)} "
              f"({len(missed)} of {len(rows)})", file=sys.stderr)
        return 1
    return 0


def _cmd_scan(args) -> int:
    import contextlib

    from .resources import check_cost, shell_cost
    from .scenes.cost import wall_dofs
    from .scan import check_grid

    from .io import check_result_path

    # the check `rhjax run --out` has (found by probing: --out x.txt wrote an HDF5 file named x.txt), before any work
    args.out = str(check_result_path(args.out))
    axes = {"E_ratio": _ratios(args, "E_ratio", "e_ratio"), "P_ratio": _ratios(args, "P_ratio", "p_ratio")}
    _, n_points = check_grid(axes)  # before the wall model is built
    batch_size = None if args.batch_size is None else check_int("batch-size", args.batch_size, 1, 4096)
    # The scan's points run one after another inside a batch (`shell_point_fn`: a continuation, not a vmap), so one
    # point's solve is in memory at a time whatever the batch size (peak RSS at h = 1: 1.33 GB for batches of 8
    # and of 32 alike; benchmarks/README.md §3b)
    wall = _wall()
    check_cost(f"rhjax scan of {n_points} points", shell_cost(wall_dofs(wall["size"], _value(args, "h"),
                                                                        wall["grading"]), n_points),
               warn=_warn, hint="use a coarser --h")
    with contextlib.ExitStack() as stack:
        client = None
        if args.workers is not None or args.scheduler is not None:
            from .distributed import cluster_client

            workers = None if args.workers is None else check_int("workers", args.workers, 1, 1024)
            # Connected before the model is built, so a wrong address fails at once.
            client = stack.enter_context(cluster_client(workers=workers, scheduler=args.scheduler))
        return _scan_on(args, axes, batch_size, client)


def _scan_on(args, axes, batch_size, client) -> int:
    """`rhjax scan` once the grid is checked: build the wall model and scan it (on `client`'s workers if given)."""
    from .scan import run_scan
    from .spec import specs
    from .wall import shell_point_fn

    model, base, fixed = _model_and_base(args)
    # (the axes' values are checked by the point function before any batch: `ShellPoint.check_axes`)
    # Every fixed value that changes a result, so that a resume with another one is refused by name:
    # the mesh (h, radius), the load convention and every WallParams field that is not an axis.
    attrs = {"h": fixed["h"], "mesh_radius": fixed["radius"], "ratio_of": model.ratio_of, "atm_offset": model.offset,
             "n_free_dofs": int(model.system.n_free),
             **{k: float(getattr(base, k)) for k in specs(type(base)) if k not in axes}}
    out = run_scan("shell_alignment", shell_point_fn(model, base), axes, args.out, batch_size=batch_size,
                   progress=not args.no_progress, attrs=attrs, client=client,
                   units={"h": "µm", "mesh_radius": "µm", "atm_offset": "MPa", "n_free_dofs": "1"})
    bad = int(np.sum(out["converged"] < 1))
    finite = out["alignment"][np.isfinite(out["alignment"])]  # JSON has no NaN: a grid of failures reports null
    compressed = int(np.sum(out["annulus_compression"] > 0))
    summary = {"out": str(args.out), "points": int(out["done"].size), "not_converged": bad,
               "compressed_annulus": compressed,
               "alignment_min": float(finite.min()) if finite.size else None,
               "alignment_max": float(finite.max()) if finite.size else None}
    if args.json:
        _print_json(summary)
    else:
        span = (f"alignment in [{summary['alignment_min']:.4g}, {summary['alignment_max']:.4g}]" if finite.size
                else "no finite alignment")
        print(f"wrote {args.out}: {summary['points']} points, {span}, {bad} not converged")
    if bad:
        print(f"rhjax: warning: {bad} of {summary['points']} points did not converge (converged = 0 in the file)",
              file=sys.stderr)
    if compressed:
        print(f"rhjax: warning: at {compressed} of {summary['points']} points part of the annulus is in compression "
              f"(annulus_compression > 0 in the file): the alignment is no measure of direction there",
              file=sys.stderr)
    return 1 if bad else 0


# ------------------------------------------------------------------------------------------------ parser


def _wall_options(p) -> None:
    """Options shared by `threshold` and `scan`; parsed by their specs in `_model_and_base`."""
    p.add_argument("--h", default="2.5", metavar="H",
                   help="patch mesh size h (µm, default %(default)s; smaller is finer and slower: h=1 ≈ 7k dofs)")
    p.add_argument("--radius", default=_SpecDefault("radius"), metavar="R", help="patch radius R (µm, default %(default)s)")
    p.add_argument("--E", default=_SpecDefault("E"), metavar="E", help="background modulus (MPa, default %(default)s)")
    p.add_argument("--turgor", default=_SpecDefault("turgor"), metavar="P",
                   help="background turgor (MPa, default %(default)s; the load is turgor − 1 atm)")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")


class _Parser(argparse.ArgumentParser):
    """An `ArgumentParser` that takes a value starting with '-' and a digit (or '.' and a digit) for a value, not an
    option: argparse (before Python 3.13) knew only `-1` and `-1.5` as negative numbers, so `--level -1e-3` and
    `--p-ratio -1:3:2` ended in "expected one argument" (found by probing) though `-1e-3` is a valid level and
    `-1:3:2` deserves its own message. No rhjax option is named like a number. The pattern is Python 3.13's own;
    its subparsers are of this class too (`add_subparsers` makes them of the parser's type)."""

    def __init__(self, *args, **kwargs):
        import re

        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"-\.?\d")


def build_parser() -> argparse.ArgumentParser:
    """The `rhjax` parser with every subcommand (`func` holds each one's handler)."""
    from ._version import __version__

    raw = argparse.RawDescriptionHelpFormatter
    parser = _Parser(prog="rhjax", description=DESCRIPTION, formatter_class=raw)
    parser.add_argument("--version", action="version", version=f"rhjax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("scenes", help="list the available scenes, one line each",
                       description="List every scene with its model kind and a one-line summary.")
    p.set_defaults(func=_cmd_scenes)

    p = sub.add_parser("run", help="run one scene, write HDF5 + PNG, print its metrics", formatter_class=raw,
                       description="Run a scene and write its results as a self-describing HDF5 file "
                                   "(groups params, metrics, mesh and one per model) and a PNG figure next to it.",
                       epilog="example: rhjax run fig2a --set k2=0.02 --out runs/fig2a_k2.h5")
    p.add_argument("scene", help="scene name (see `rhjax scenes`)")
    p.add_argument("--out", metavar="FILE.h5", help="output file (default: SCENE.h5 in the current folder)")
    p.add_argument("--set", action="append", metavar="NAME=VALUE",
                   help="override a scene parameter (repeatable); unknown names list the valid ones")
    p.add_argument("--quick", action="store_true", help="smaller mesh / looser tolerances for a fast look")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object on stdout")
    p.add_argument("--no-figure", action="store_true", help="skip the PNG figure")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("reproduce", help="regenerate every result of the paper: HDF5, figures, report.md",
                       description="Run every paper scene (Figs 2A-D, 3A-E, 4A-D), write one HDF5 file and PNG per "
                                   "scene under OUT/scenes/, one figure per paper figure (OUT/fig2.png ...) and "
                                   "OUT/report.md comparing each paper statement with the measured metric.")
    p.add_argument("--out", default="out", metavar="DIR", help="output folder (default: out)")
    p.add_argument("--quick", action="store_true",
                   help="coarse wall meshes: the whole run in about half a minute once compiled programs are cached")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--helpers", type=int, default=None, metavar="N",
                   help="helper processes (0-8) drawing the figures while this one computes and, from 2 on, running "
                        "the ROP scenes and Fig 3A's wall while it solves the patch walls (default: 2 on a machine "
                        "of 2 cores or more; 0: everything in this process)")
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("export", help="export a result file's meshes and fields for ParaView (.vtu/.vtk; "
                                      ".xdmf for walls)",
                       description="Write the cell-membrane polygons (with ROP/auxin cell data) and/or the deformed "
                                   "wall (with stresses) of an rhjax HDF5 result as VTU or VTK (a wall also as "
                                   "XDMF) via meshio.")
    p.add_argument("file", help="an rhjax result .h5")
    p.add_argument("--out", metavar="FILE.vtu", help="output file (default: next to the input, .vtu)")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser(
        "threshold", help="pressure ratio P* at which the stress around a patch turns radial", formatter_class=raw,
        description="Find the patch/background turgor ratio P* where the radial alignment of the wall stress "
                    "just outside the patch (area mean of (σrr−σθθ)/(σrr+σθθ) over R ≤ r ≤ 1.5R) equals a level, "
                    "for a patch of modulus E_ratio × E. Safeguarded Newton with implicit gradients; the number "
                    "of forward shell solves is reported.",
        epilog="examples:\n  rhjax threshold --e-ratio 0.7\n  rhjax threshold --e-ratio 0.5:1.0:6 --level uniform --json")
    p.add_argument("--e-ratio", required=True, metavar="X|a:b:n", help="patch/background modulus ratio (or a range)")
    p.add_argument("--level", default="0", metavar="L|uniform",
                   help="alignment level in [-1, 1] (default 0 = isotropic; 'uniform' = the uniform wall's value)")
    p.add_argument("--p0", default="2.0",
                   help="starting pressure ratio, inside the search's bounds rhjax.threshold.P_BOUNDS (default "
                        "%(default)s)")
    _wall_options(p)
    p.set_defaults(func=_cmd_threshold)

    p = sub.add_parser(
        "scan", help="radial alignment on an (E ratio × pressure ratio) grid, to HDF5 (resumable)", formatter_class=raw,
        description="Evaluate the radial alignment of the shell equilibrium on the grid E_ratio × P_ratio, in "
                    "batches (each batch's points one after another in one compiled program; the batch split over all "
                    "JAX devices, compiled once per device), streamed to an HDF5 file "
                    "after every batch; rerunning the same command resumes a killed scan.",
        epilog="example:\n  rhjax scan --e-ratio 0.5:1.0:6 --p-ratio 1:3:5 --out scan.h5 --h 2.5")
    p.add_argument("--e-ratio", required=True, metavar="a:b:n", help="E ratios: linspace(a, b, n)")
    p.add_argument("--p-ratio", required=True, metavar="a:b:n", help="pressure (turgor) ratios: linspace(a, b, n)")
    p.add_argument("--out", required=True, metavar="FILE.h5", help="output HDF5 file (resumed if it exists)")
    p.add_argument("--batch-size", type=int, default=None,
                   help="points per compiled batch, a continuation (default 32: rhjax.wall.SCAN_BATCH)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="N",
                       help="run the batches on a local Dask cluster of N worker processes (needs rhjax[cluster])")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="run the batches on the workers of the Dask scheduler at ADDRESS (tcp://HOST:PORT); "
                            "this process still writes --out")
    _wall_options(p)
    p.set_defaults(func=_cmd_scan)
    return parser


def _outputs(args) -> list[Path]:
    """The files a command writes (every one atomically: whole or not at all), for what an interruption left."""
    command = getattr(args, "command", None)
    if command == "scan":
        return [Path(args.out)]
    if command == "run":
        out = Path(f"{args.scene}.h5" if args.out is None else args.out)
        return [out, out.with_suffix(".png")]
    if command == "reproduce":
        folder = Path(args.out)
        return sorted(folder.glob("*.png")) + sorted((folder / "scenes").glob("*.h5")) + sorted(
            (folder / "scenes").glob("*.png")) + [folder / "report.md"]
    if command == "export":
        from .export import output_paths

        return list(output_paths(args.file, args.out))
    return []


def _stamps(args) -> dict[str, int | None]:
    """`{file: modification time (ns), None where there is none}` of a command's outputs (`_outputs`)."""
    try:
        paths = _outputs(args)
    except (ValueError, OSError):  # a name the command itself refuses ('.', '') has no output to look at
        paths = []
    out = {}
    for path in paths:
        try:
            out[str(path)] = path.stat().st_mtime_ns if path.is_file() else None
        except OSError:
            out[str(path)] = None
    return out


def _what_is_left(args, before: dict) -> str:
    """What an interrupted command leaves, as it is: the files it wrote (each whole: every write is atomic) or that it
    wrote none, told from the outputs' `_stamps` `before` it ran; for a scan whether its file holds points to resume
    from. Found by probing: a scan interrupted in its first compile said "files written so far are complete" where
    no file existed."""
    mine = [p for p, t in _stamps(args).items() if t is not None and before.get(p) != t]
    if getattr(args, "command", None) == "scan":
        out = Path(args.out)
        if mine:
            return f"{out} holds every batch finished, each whole; rerun the same command to resume"
        if out.exists():
            return f"no batch finished in this run; {out} holds the earlier runs' points: rerun the same command to resume"
        return f"before the first batch finished: no file was written, {out} does not exist"
    return f"written whole: {', '.join(mine)}" if mine else "no file was written"


#: Seconds a SIGTERM waits for the run to end on its own (a scan writes what it computed, at its next batch)
#: before the process exits anyway: Python runs a signal handler only between bytecodes, and a compiled program
#: can hold the main thread for minutes (a solve without a steady state ignored `timeout`'s SIGTERM).
TERM_GRACE = 10.0


class _TermWatchdog:
    """A thread that learns of SIGTERM at once, through the interpreter's wakeup file descriptor (written by the
    C-level handler from whatever thread the signal lands on), and ends the process `TERM_GRACE` seconds later if
    the handler in the main thread has not ended the run by then. Files stay whole: every write is atomic."""

    def __init__(self, left=lambda: "every file is written whole or not at all"):
        import os
        import signal
        import threading

        self._left = left  # what the run leaves, said when the grace is over

        self._read, self._write = os.pipe()
        os.set_blocking(self._write, False)
        try:
            self._previous = signal.set_wakeup_fd(self._write, warn_on_full_buffer=False)
        except ValueError:  # not the main thread (an embedding caller): no watchdog
            self._previous = None
            os.close(self._read), os.close(self._write)
            self._read = None
            return
        self._thread = threading.Thread(target=self._watch, name="rhjax-sigterm", daemon=True)
        self._thread.start()

    def _watch(self):
        import os
        import signal
        import time

        while True:
            try:
                data = os.read(self._read, 64)
            except OSError:
                return  # closed: the run ended
            if not data or 0 in data:  # 0: `close` (no signal has number 0)
                return
            if signal.SIGTERM in data:
                time.sleep(TERM_GRACE)
                print(f"rhjax: terminated (SIGTERM; {self._left()})", file=sys.stderr, flush=True)
                os._exit(128 + signal.SIGTERM)

    def close(self):
        import os
        import signal

        if self._read is None:
            return
        signal.set_wakeup_fd(self._previous)
        os.write(self._write, b"\0")  # ends the thread's read before its descriptor is closed (and reused)
        self._thread.join(timeout=5.0)
        os.close(self._write)
        os.close(self._read)
        self._read = None


def main(argv: list[str] | None = None) -> int:
    """Run the command line `argv` (default `sys.argv[1:]`); returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    import logging
    import signal

    before = _stamps(args)  # what the outputs were before the command: what it wrote is what changed
    interrupted = []

    def on_sigint(signum, frame):
        # Remember the Ctrl-C before raising: when it lands inside a JAX host callback (the sparse solves),
        # XLA re-raises it as a runtime error, which must still be reported as an interruption.
        interrupted.append(signum)
        raise KeyboardInterrupt

    def not_after_ctrl_c(record) -> bool:
        # JAX logs the KeyboardInterrupt raised inside a callback with its traceback: not news to the user
        return not interrupted

    def show_warning(message, category, filename, lineno, file=None, line=None):
        # a warning of the Python API (a long run, no convergence) as the command line says things: one line
        print(f"rhjax: warning: {message}", file=sys.stderr)

    callback_log = logging.getLogger("jax._src.callback")
    callback_log.addFilter(not_after_ctrl_c)
    # SIGTERM (`timeout`, a batch scheduler's kill) ends a run as Ctrl-C does: a scan writes what it computed,
    # temporaries and the lock are removed
    previous = signal.signal(signal.SIGINT, on_sigint)
    previous_term = signal.signal(signal.SIGTERM, on_sigint)
    watchdog = _TermWatchdog(lambda: _what_is_left(args, before))
    previous_show, warnings.showwarning = warnings.showwarning, show_warning
    try:
        return args.func(args)
    except RhjaxError as exc:
        if not interrupted:
            print(f"rhjax: error: {exc}", file=sys.stderr)
            return 2
    except KeyboardInterrupt:
        pass
    except Exception:
        if not interrupted:
            raise
    finally:
        watchdog.close()
        signal.signal(signal.SIGINT, previous)
        signal.signal(signal.SIGTERM, previous_term)
        warnings.showwarning = previous_show
        callback_log.removeFilter(not_after_ctrl_c)
    print(f"rhjax: interrupted ({_what_is_left(args, before)})", file=sys.stderr)
    return 128 + (interrupted[0] if interrupted else signal.SIGINT)  # 130 for Ctrl-C, 143 for SIGTERM


if __name__ == "__main__":
    sys.exit(main())
