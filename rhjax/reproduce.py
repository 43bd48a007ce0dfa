"""`rhjax reproduce`: every result of the paper regenerated, checked against the paper's statements
and laid out as one figure per paper figure plus `report.md`.

Each check compares a measured metric with what the paper states; the report's "agrees" column is
`yes`, or `no` with a pointer to the README section that explains the difference from the model.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import functools
import math
import time
from collections.abc import Callable
from pathlib import Path

from ._version import __version__
from .io import atomic_path, check_writable

PAPER_FIGURES = {
    "fig2": ("fig2a", "fig2b", "fig2c", "fig2d"),
    "fig3": ("fig3a", "fig3b", "fig3c", "fig3d", "fig3e"),
    "fig4": ("fig4a", "fig4b", "fig4c", "fig4d"),
}


@dataclasses.dataclass(frozen=True)
class Check:
    """One row of the report: a paper statement and how to test it on the results."""

    figure: str
    statement: str
    test: Callable[[dict], tuple[str, bool]]
    explained: str = ""


def _m(results, scene, key):
    return results[scene].metrics[key]


def _fmt(x):
    return "nan" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3g}"


def _check_fig2a(r):
    n, ax, lat, g = (_m(r, "fig2a", k) for k in ("rop_peaks", "rop_peak_axial", "rop_peak_lateral", "auxin_gradient"))
    ok = n == 1 and ax < 0.4 and 1 / 3 <= lat <= 2 / 3 and 0.1 <= g <= 0.3
    return f"gradient {g:.1%}; {n:.0f} peak at {ax:.2f} along, {lat:.2f} across", ok


def _check_fig2b(r):
    n = _m(r, "fig2b", "rop_peaks")
    ra = r["fig2b"].groups["rop"]["Ra"]
    return f"{n:.0f} peak(s); Ra max/min = {ra.max() / ra.min():.3g}", n == 0


def _check_fig2c(r):
    n, ax = _m(r, "fig2c", "rop_peaks"), _m(r, "fig2c", "rop_peak_axial")
    return (f"{n:.0f} peak at {ax:.2f} along (fig2a: {_m(r, 'fig2a', 'rop_peak_axial'):.2f})",
            n == 1 and ax > _m(r, "fig2a", "rop_peak_axial") and 0.3 <= ax <= 0.7)


def _check_fig2d(r):
    n = _m(r, "fig2d", "rop_peaks")
    return f"{n:.0f} peak(s)", n >= 2


def _check_fig3a(r):
    f, o = _m(r, "fig3a", "transverse_fraction"), _m(r, "fig3a", "transverse_order")
    return f"{f:.0%} of the wall transverse (order {o:+.2f})", f > 0.5


def _align(r, s):
    return _m(r, s, "radial_alignment"), _m(r, s, "radial_alignment_uniform")


def _check_fig3b(r):
    a, u = _align(r, "fig3b")
    return f"alignment {a:+.3f} (uniform {u:+.3f})", a < u and a < 0


def _check_fig3c(r):
    a, u = _align(r, "fig3c")
    return f"alignment {a:+.3f} (uniform {u:+.3f})", a > u


def _check_fig3d(r):
    s, u, t = (_m(r, "fig3d", f"w_center_{k}") for k in ("soft", "uniform", "stiff"))
    return f"centre deflection soft {s:.4g} > uniform {u:.4g} > stiff {t:.4g} µm", s > u > t


def _check_fig3e(r):
    a, u = _align(r, "fig3e")
    return f"alignment {a:+.3f} (uniform {u:+.3f})", a > u


def _check_fig4a(r):
    a, u = _align(r, "fig4a")
    return f"alignment {a:+.3f} (uniform {u:+.3f})", a > u


def _check_fig4b(r):
    a, soft = _m(r, "fig4b", "radial_alignment"), _m(r, "fig3b", "radial_alignment")
    cross = _m(r, "fig4d", "P_ratio_crossing_patch")
    return (f"alignment {a:+.3f} vs soft patch alone {soft:+.3f}; soft patch turns radial (> 0) at "
            f"pressure ratio {_fmt(cross)}", a > soft and not math.isnan(cross))


def _check_fig4c(r):
    a, stiff = _m(r, "fig4c", "radial_alignment"), _m(r, "fig3c", "radial_alignment")
    return f"alignment {a:+.3f} vs stiff patch alone {stiff:+.3f}", a > stiff


def _check_fig4d(r):
    cross = _m(r, "fig4d", "P_ratio_crossing_patch")
    au = _m(r, "fig4d", "alignment_at_max_ratio_uniform")
    return (f"soft patch crosses 0 at pressure ratio {_fmt(cross)}; uniform-material patch at the largest ratio: "
            f"{au:+.3f}", not math.isnan(cross) and cross > 1.2)


CHECKS = (
    Check("Fig 2A", "With a ~20 % auxin gradient one ROP patch forms, central, towards the basal end.", _check_fig2a),
    Check("Fig 2B", "Constant auxin 1.1: low ROP activation, no clear peaks.", _check_fig2b,
          "README, 'Where the model differs from the paper'"),
    Check("Fig 2C", "Constant auxin 1.2: one peak, closer to the middle of the cell axis.", _check_fig2c),
    Check("Fig 2D", "Constant auxin 1.3: several peaks throughout the cell.", _check_fig2d,
          "README, 'Where the model differs from the paper'"),
    Check("Fig 3A", "Rectangular wall: first principal stress mostly across the long axis.", _check_fig3a),
    Check("Fig 3B", "Softened patch: circumferential stress around it.", _check_fig3b),
    Check("Fig 3C", "Stiffened patch: radial stress around it.", _check_fig3c),
    Check("Fig 3D", "Softened patch bulges, stiffened patch flattens.", _check_fig3d),
    Check("Fig 3E", "Close to a stiffened patch the maximal stress is radial.", _check_fig3e),
    Check("Fig 4A", "Extra pressure in the patch gives radial stress.", _check_fig4a),
    Check("Fig 4B", "Extra pressure can turn a softened patch radial, above a threshold.", _check_fig4b),
    Check("Fig 4C", "Stiffening plus pressure: more strongly radial than stiffening alone.", _check_fig4c),
    Check("Fig 4D", "A large pressure difference is needed to turn the pattern radial.", _check_fig4d),
)


def reproduce(out: str | Path = "out", *, quick: bool = False, progress: bool = True,
              helpers: int | None = None) -> Path:
    """Run every paper scene, write HDF5 + PNG per scene, one figure per paper figure, `report.md`.

    **Main arguments:**

    - `out`: output folder (created).
    - `quick`: the scenes' quick settings (coarser wall meshes), for a look in well under a minute
      of simulation.

    **Other arguments:**

    - `progress`: a progress bar over the scenes.
    - `helpers`: helper processes (`rhjax.workers.Helpers`, 0-8) that draw the figures while this process
      computes and, from two helpers on, run the scenes that share no program with the largest group (the
      ROP scenes, Fig 3A's rectangular wall) while this one solves the patch walls; 0 runs
      everything here, one step after the other. Default 2 where two cores or more are available, else 0
      (on 2 cores, `--quick` warm: 0 helpers 44-46 s, 1 34-40 s, 2 31-37 s; benchmarks/README.md). The HDF5
      files and the report are written by this process, the figures by the helpers, each atomically.

    Returns the path of `report.md`. The whole run's memory and time are estimated first (`rhjax.resources`):
    `ResourceError` when a scene cannot fit in memory, a `CostWarning` when it all should take more than a few
    minutes. A figure that cannot be drawn raises `FigureError` naming it, once every scene is saved.
    """
    from .errors import FigureError, FileError, check_int
    from .plot import draw_atomically, paper_figure
    from .resources import Cost, check_cost
    from .scenes.cost import program_group, scene_cost, scenes_cost
    from .scenes.registry import get_scene
    from .workers import Helpers

    helpers = default_helpers() if helpers is None else check_int("helpers", helpers, 0, 8)
    if str(out) == "":  # Path("") is the current folder: a dozen files would land there unasked
        raise FileError("cannot write into '': the folder name is empty (give a folder, e.g. out)")
    out = check_writable(Path(out) / "report.md").parent
    check_writable(out / "scenes" / "fig2a.h5")
    names = [n for group in PAPER_FIGURES.values() for n in group]
    pairs = dict((n, (get_scene(n), get_scene(n).resolve(quick=quick))) for n in names)
    # With two helpers or more, the scenes are split by the programs they share (`program_group`: the same
    # kind and mesh run in one process, in order, so each program is traced and loaded once): the largest
    # group runs here, the others in the first helper; the figures go to the least busy helper. With one
    # helper, it only draws. The two processes' memory adds up; their times overlap.
    groups: dict = {}
    for n in names:
        groups.setdefault(program_group(*pairs[n]), []).append(n)
    here = max(groups.values(), key=len) if helpers >= 2 else names
    elsewhere = [n for n in names if n not in here]
    largest = max((scene_cost(*pairs[n]) for n in names), key=lambda c: c.memory)
    total = scenes_cost([pairs[n] for n in here])
    if elsewhere:
        other = scenes_cost([pairs[n] for n in elsewhere])
        total = Cost(total.memory + other.memory, max(total.seconds, other.seconds), "")
    check_cost(f"reproduce{' --quick' if quick else ''}", Cost(total.memory, total.seconds,
                                                               f"{len(names)} scenes, the largest {largest.basis}"
                                                               + (" (two processes)" if elsewhere else "")))
    results, times, drawing, failures = {}, {}, [], []
    figures = {fig: out / f"{fig}.png" for fig in PAPER_FIGURES}
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(names, desc="reproduce", unit="scene")

    def draw(plot, path):
        if pool is None:
            draw_atomically(plot, path)
        else:
            drawing.append((path, pool.submit(draw_atomically, plot, path)))

    def finished(name, result, seconds):
        results[name], times[name] = result, seconds
        h5 = out / "scenes" / f"{name}.h5"
        result.save(h5, figure=False)
        if result.plot is not None:
            draw(result.plot, result.figure_path(h5))
        if bar is not None:
            bar.update()
        for fig, group in PAPER_FIGURES.items():  # a paper figure as soon as its scenes are done
            if name in group and all(n in results for n in group):
                draw(functools.partial(paper_figure, fig, [results[n] for n in group]), figures[fig])

    with Helpers(helpers) if helpers else contextlib.nullcontext() as pool:
        remote = {n: pool.submit(_timed_scene, n, quick, helper=0) for n in elsewhere}

        def collect(block):
            for n, future in list(remote.items()):
                if block or future.done():
                    finished(n, *pool.result(future))
                    del remote[n]

        for name in names:
            if name in remote:
                continue
            if bar is not None:
                bar.set_postfix_str(name)
            finished(name, *_timed_scene(name, quick))
            collect(block=False)
        if bar is not None:
            bar.set_postfix_str("figures")
        collect(block=True)
        for path, future in drawing:
            try:
                pool.result(future)
            except Exception as exc:
                failures.append(f"{path}: {exc}")
    if bar is not None:
        bar.close()
    if failures:
        raise FigureError("could not draw " + "; ".join(failures) + " (every scene's HDF5 file is written)")
    times = {n: times[n] for n in names}
    return _write_report(out, {n: results[n] for n in names}, times, figures, quick)


def default_helpers() -> int:
    """Helper processes `reproduce` starts by default: 2 where this process may use two cores or more, else 0."""
    from .resources import usable_cores  # noqa: PLC0415

    return 2 if len(usable_cores()) >= 2 else 0


def _timed_scene(name, quick):
    """`(run_scene(name, quick=quick), seconds)`: a module-level function, so that a helper process can run it."""
    from .scenes.run import run_scene

    tic = time.perf_counter()
    result = run_scene(name, quick=quick)
    return result, time.perf_counter() - tic


def _write_report(out, results, times, figures, quick) -> Path:
    lines = [
        "# rhjax reproduction of Krupinski et al. (2016)",
        "",
        f"rhjax {__version__}, {_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}"
        f"{', quick mode (coarse wall meshes)' if quick else ''}; total simulation time {sum(times.values()):.0f} s.",
        "",
        "| figure | paper | rhjax measured | agrees |",
        "|---|---|---|---|",
    ]
    for check in CHECKS:
        measured, ok = check.test(results)
        agree = "yes" if ok else ("no — see " + check.explained if check.explained else "no")
        lines.append(f"| {check.figure} | {check.statement} | {measured} | {agree} |")
    lines += ["", "## Figures", ""]
    for fig, path in figures.items():
        lines.append(f"- `{Path(path).name}`: panels {', '.join(PAPER_FIGURES[fig])}")
    lines += ["", "## Scenes", "", "| scene | wall time (s) | file |", "|---|---|---|"]
    for name, t in times.items():
        lines.append(f"| {name} | {t:.1f} | `scenes/{name}.h5` |")
    path = out / "report.md"
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return path


def report_rows(report: str | Path) -> dict[str, tuple[str, str]]:
    """Parse `report.md` back into `{figure: (rhjax measured, agrees)}` (used by the tests)."""
    rows = {}
    for line in Path(report).read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[0].startswith("Fig "):
            rows[cells[0]] = (cells[2], cells[3])
    return rows


__all__ = ["CHECKS", "PAPER_FIGURES", "report_rows", "reproduce"]
