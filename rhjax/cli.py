"""The `rhjax` command line."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

DESCRIPTION = """\
rhjax: differentiable simulator of root-hair initiation (after Krupinski et al. 2016,
Front. Plant Sci. 7:1560). Two models: auxin-driven ROP patterning on the outer membrane of a
root epidermal cell, and the outer cell wall as a St Venant-Kirchhoff shell under turgor.

examples:
  rhjax scenes                         list the scenes (one per paper panel, and more)
  rhjax run fig2a                      run a scene, write fig2a.h5 and fig2a.png
  rhjax run fig2d --set t=0.14 --json  override a parameter, print metrics as JSON
"""


def _cmd_scenes(args) -> int:
    from .scenes.registry import SCENES

    width = max(len(n) for n in SCENES)
    for name, scene in SCENES.items():
        print(f"{name:<{width}}  [{scene.kind}]  {scene.summary}")
    return 0


def _cmd_run(args) -> int:
    from .scenes.registry import get_scene
    from .scenes.run import run_scene

    scene = get_scene(args.scene)
    overrides = scene.parse_overrides(args.set or [])
    out = Path(args.out or f"{scene.name}.h5")
    if not args.json:
        print(f"running {scene.name}: {scene.summary}", file=sys.stderr)
    result = run_scene(scene.name, overrides, quick=args.quick)
    result.save(out, figure=not args.no_figure)
    if args.json:
        print(json.dumps(result.metrics))
    else:
        print(f"{scene.name}  ({scene.kind}{', quick' if args.quick else ''})")
        for k, v in result.metrics.items():
            unit = result.units.get(k, "")
            print(f"  {k:<28} {v:.6g} {unit}")
        print(f"wrote {out}" + ("" if args.no_figure else f" and {out.with_suffix('.png')}"))
    return 0


def _cmd_reproduce(args) -> int:
    from .reproduce import reproduce

    report = reproduce(args.out, quick=args.quick, progress=not args.no_progress)
    print(report.read_text())
    print(f"wrote {report} and the figures next to it")
    return 0


def _cmd_export(args) -> int:
    from .export import export_paraview

    for path in export_paraview(args.file, args.out):
        print(f"wrote {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rhjax", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    from . import __version__
    parser.add_argument("--version", action="version", version=f"rhjax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("scenes", help="list the available scenes, one line each",
                       description="List every scene with its model kind and a one-line summary.")
    p.set_defaults(func=_cmd_scenes)

    p = sub.add_parser("run", help="run one scene, write HDF5 + PNG, print its metrics",
                       description="Run a scene and write its results as a self-describing HDF5 file "
                                   "(groups params, metrics, mesh and one per model) and a PNG figure next to it.",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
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
    p.add_argument("--quick", action="store_true", help="coarse wall meshes: the whole run in about a minute")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("export", help="export a result file's meshes and fields for ParaView (.vtu/.xdmf)",
                       description="Write the cell-membrane polygons (with ROP/auxin cell data) and/or the deformed "
                                   "wall (with stresses) of an rhjax HDF5 result as VTU (or XDMF) via meshio.")
    p.add_argument("file", help="an rhjax result .h5")
    p.add_argument("--out", metavar="FILE.vtu", help="output file (default: next to the input, .vtu)")
    p.set_defaults(func=_cmd_export)
    _register_extra_commands(sub)
    return parser


def _register_extra_commands(sub) -> None:
    """Subcommands that live next to the features they drive (threshold, scan, reproduce, export)."""
    import importlib

    for module in ("rhjax.commands",):
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
            continue
        mod.register(sub)


def _enable_compile_cache() -> None:
    """Keep compiled programs between runs (~/.cache/rhjax/jax; RHJAX_NO_CACHE=1 turns it off):
    the second `rhjax run` of a scene skips most of its compile time."""
    if os.environ.get("RHJAX_NO_CACHE") == "1" or "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "rhjax" / "jax"
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(cache)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")


def main(argv: list[str] | None = None) -> int:
    # Single-threaded BLAS: OpenBLAS threads fight over small matrices on few cores (benchmarks/README.md).
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    _enable_compile_cache()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    from .errors import RhjaxError

    try:
        return args.func(args)
    except RhjaxError as exc:
        print(f"rhjax: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rhjax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
