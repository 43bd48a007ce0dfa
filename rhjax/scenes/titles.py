"""Figure titles that say what a run ran and what it measured (`Scene.title`).

A scene's `summary` is the paper's expectation at the scene's own values ("stiffened patch (130 MPa): radial
stress around it"); a run with other values, or one whose result differs from the paper, must not be titled with
it (found by probing: `fig3c --set E_ratio=0.5` was titled "stiffened patch (130 MPa): radial stress" over an
alignment of -0.150). So the title is made from the run's parameters (the patch's modulus and pressure, the
auxin) and its metrics (the sign of the alignment, the ROP peaks' count and position). Pure Python on the
resolved parameters and the metrics: drawing a figure in a helper process imports no model for it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping


def describe(scene, p: Mapping[str, object], metrics: Mapping[str, float] | None) -> tuple[str, str]:
    """`(what ran, what it gave)` for a run of `scene` with resolved parameters `p`; the second is "" without
    `metrics`."""
    what, outcome = {"rop": _rop, "shell": _shell, "coupled": _coupled}[scene.kind](scene, p, metrics or {})
    return what, outcome if metrics else ""


# --------------------------------------------------------------------------------------------------- words


def _position(axial: float, lateral: float) -> str:
    """Where a ROP peak lies, in words and numbers (0 = basal end / one side, 1 = apical end / the other)."""
    along = "basal" if axial < 1 / 3 else "apical" if axial > 2 / 3 else "mid-cell"
    across = "central" if 1 / 3 <= lateral <= 2 / 3 else "at the cell's side"
    return f"{along}, {across} ({axial:.2f} along, {lateral:.2f} across)"


def _peaks(m: Mapping[str, float]) -> str:
    n = m.get("rop_peaks")
    if n is None or not math.isfinite(n):
        return ""
    n = int(n)
    if n == 0:
        return "no ROP peak"
    where = _position(m["rop_peak_axial"], m["rop_peak_lateral"])
    return f"one ROP peak, {where}" if n == 1 else f"{n} ROP peaks, the highest {where}"


def _direction(a: float) -> str:
    """The stress pattern a radial alignment measures (+1 radial, -1 circumferential)."""
    if not math.isfinite(a):
        return "no stress direction (the alignment is not finite)"
    return "radial" if a > 0 else "circumferential" if a < 0 else "isotropic"


def _alignment(m: Mapping[str, float], where: str = "around it") -> str:
    a, u = m["radial_alignment"], m.get("radial_alignment_uniform")
    text = f"{_direction(a)} stress {where} (alignment {a:+.3f}" + (f", uniform wall {u:+.3f})" if u is not None
                                                                     else ")")
    if m.get("valid", 1.0) == 0.0:  # the run's warning says why (compression, strain, thickness, deflection)
        text += "; outside the wall model's valid range"
    return text


def _material(E: float, ratio: float, noun: str = "patch") -> str:
    """The patch's modulus in words: softened / stiffened / the wall's own, with its value in MPa."""
    kind = "softened" if ratio < 1 else "stiffened" if ratio > 1 else "unchanged"
    return f"{kind} {noun} ({E * ratio:g} MPa)"


def _pressure(turgor: float, ratio: float, ratio_of: str = "turgor", where: str = " in the patch") -> str:
    """The patch's pressure in words: its turgor against the wall's (or the ratio of the applied loads)."""
    if ratio == 1:
        return f"no extra pressure{where}"
    more = "extra" if ratio > 1 else "less"
    if ratio_of == "load":
        return f"{more} load{where} ({ratio:g} x the wall's)"
    return f"{more} pressure{where} ({turgor * ratio:g} vs {turgor:g} MPa)"


# ---------------------------------------------------------------------------------------------- by kind


def _rop(scene, p, m):
    if "auxin_transport" in scene.effects:
        gradient = m.get("auxin_gradient")
        what = ("auxin gradient" + (f" {gradient:.0%}" if gradient is not None else "")
                + " (basal source, apical sink)")
    else:
        what = f"constant auxin {p['t'] / p['q']:g}"
    outcome = _peaks(m)
    if outcome and m.get("converged", 1.0) == 0.0:
        outcome += ", not at steady state"
    return what, outcome


def _shell(scene, p, m):
    fx = scene.effects
    if p["geometry"] == "rect":
        what = f"rectangular wall {p['length']:g} x {p['width']:g} x {p['thickness']:g} µm under turgor"
        f = m.get("transverse_fraction")
        return what, "" if f is None else f"first principal stress across the long axis on {f:.0%} of the wall"
    if "deflection_profiles" in fx:  # the scene also solves the mirrored patch 2 - E_ratio
        r = p["E_ratio"]
        what = (f"deflection profiles across a {p['E'] * r:g} MPa and a {p['E'] * (2 - r):g} MPa patch "
                f"({p['E']:g} MPa wall)")
        if "w_center_soft" not in m:
            return what, ""
        u = m["w_center_uniform"]

        def bulge(w, E):
            return f"the {E:g} MPa patch " + ("bulges" if w > u else "flattens" if w < u else "keeps the wall's")

        return what, (f"{bulge(m['w_center_soft'], p['E'] * r)}, {bulge(m['w_center_stiff'], p['E'] * (2 - r))} "
                      f"(centre deflection {m['w_center_soft']:.3g} / {m['w_center_stiff']:.3g} µm, "
                      f"uniform {u:.3g} µm)")
    parts = []
    if "patch_material" in fx:
        parts.append(_material(p["E"], p["E_ratio"]))
    if "patch_pressure" in fx and "pressure_sweep" not in fx:
        parts.append(_pressure(p["turgor"], p["P_ratio"], p["ratio_of"]))
    if "pressure_sweep" in fx:
        what = (f"alignment vs patch pressure ratio 1..{p['sweep_max']:g}, uniform material and "
                + _material(p["E"], p["E_ratio"]))
        if "alignment_at_max_ratio_patch" not in m:
            return what, ""
        end = _direction(m["alignment_at_max_ratio_patch"])
        cross = m["P_ratio_crossing_patch"]
        return what, (f"the patch's alignment crosses 0 at ratio {cross:.3g}, {end} at {p['sweep_max']:g}"
                      if math.isfinite(cross) else f"the patch stays {end} up to ratio {p['sweep_max']:g}")
    if not parts:
        what = f"uniform {p['size']:g} x {p['size']:g} x {p['thickness']:g} µm wall under turgor {p['turgor']:g} MPa"
        return what, _alignment({k: v for k, v in m.items() if k != "radial_alignment_uniform"},
                                "around the wall's centre") if "radial_alignment" in m else ""
    what = " with ".join(parts) + (", close-up" if "close_up" in fx else "")
    return what, _alignment(m) if "radial_alignment" in m else ""


def _coupled(scene, p, m):
    changes = [t for t, on in ((_material(p["E"], p["E_ratio"], "wall"), p["E_ratio"] != 1),
                               (_pressure(p["turgor"], p["P_ratio"], where=""),
                                p["P_ratio"] != 1)) if on]
    what = ("auxin -> ROP patch -> " + (" with ".join(changes) if changes else "an unchanged wall")
            + " where ROP is active")
    if "radial_alignment" not in m:
        return what, ""
    return what, f"{_peaks(m)}; {_alignment(m, 'around the patch')}"
