"""Wall-mechanics scenes (paper Figs 3-4): mesh, material and load from scene data, then solve.

Only the effects a scene names are built: without `patch_material` the wall keeps scalar moduli
(no per-element fields), without `patch_pressure` the load is a scalar on the conservative path.
"""

from __future__ import annotations

import functools
import time
import warnings

import jax.numpy as jnp
import numpy as np

from ..errors import ParameterError
from .result import SceneResult, metric_values

SHELL_METRIC_DOC = {
    "radial_alignment": "area-weighted mean of (s_rr - s_tt)/(s_rr + s_tt) of the Cauchy membrane stress over the "
                        "annulus R <= r <= 1.5R (+1 radial, -1 circumferential, 0 isotropic; rhjax.analysis.alignment)",
    "radial_alignment_uniform": "the same metric for the uniform wall (background E and pressure everywhere)",
    "w_max": "largest out-of-plane displacement",
    "w_center": "out-of-plane displacement at the patch centre (wall centre)",
    "newton_iterations": "Newton steps over all load levels",
    "residual": "final equilibrium residual norm",
    "load_steps": "load levels used (1 = no continuation needed)",
    "max_strain": "largest principal Green-Lagrange membrane strain (the SVK law is credible below 0.1)",
    "annulus_compression": "area share of the alignment annulus where s_rr or s_tt is compressive (< 0; 0 for a "
                           "wall in tension; above 0 radial_alignment is no measure of direction)",
    "valid": "1 when thickness, strain and deflection are in the range where the thin SVK wall model is credible "
             "and the alignment annulus is in tension, else 0 (the reason is in the run's warning)",
    "transverse_fraction": "area fraction of the wall whose first principal stress is closer to the short "
                           "(transverse) axis than to the long axis",
    "transverse_order": "area-weighted mean of cos 2(angle between first principal stress and the transverse axis)",
}

# Metric units and descriptions beyond SHELL_METRIC_DOC; the fields' are `rhjax.scenes.result.FIELD_DOC`.
UNITS = {"w_max": "µm", "w_center": "µm", "w_center_soft": "µm", "w_center_stiff": "µm", "w_center_uniform": "µm",
         "residual": "µN", "energy": "µN·µm"}

METRIC_DOC_EXTRA = {
    "energy": "strain energy of the wall at equilibrium",
    "w_center_soft": "out-of-plane displacement at the wall centre with the softened patch (E_ratio; Fig 3D)",
    "w_center_stiff": "the same with the stiffened patch (2 - E_ratio)",
    "w_center_uniform": "the same for the uniform wall",
    "alignment_at_max_ratio_uniform": "radial_alignment at the sweep's largest P_ratio, uniform modulus",
    "alignment_at_max_ratio_patch": "radial_alignment at the sweep's largest P_ratio, the scene's E_ratio patch",
    "P_ratio_crossing_patch": "first P_ratio of the sweep where the patch-material alignment crosses 0 "
                              "(circumferential to radial; linear between sweep points, NaN if none)",
    "load_ratio": "patch load / background load (turgor minus the atmospheric offset)",
    "turgor_ratio": "patch turgor / background turgor",
}


def wall_mesh(p):
    """The wall mesh a scene asks for (square patch wall or elongated cell wall).

    Cached by its defining parameters: scenes on the same mesh in one process share the mesh
    object, hence its sparse pattern and compiled residual/tangent (keyed on the mesh).
    """
    if p["geometry"] == "rect":
        return _mesh("rect", p["length"], p["width"], p["h"], p["grading"])
    return _mesh("patch", p["size"], p["radius"], p["h"], p["grading"])


@functools.lru_cache(maxsize=16)
def _mesh(kind, a, b, h, grading):
    from ..mesh.wall import patch_mesh, rect_wall_mesh

    return rect_wall_mesh(a, b, h, grading) if kind == "rect" else patch_mesh(a, b, h, grading)


def wall_material(mesh, p, effects, E_ratio=None):
    from ..shell import ShellMaterial

    if "patch_material" not in effects:
        return ShellMaterial(p["E"], p["nu"], p["thickness"])
    ratio = p["E_ratio"] if E_ratio is None else E_ratio
    return ShellMaterial.with_patch(mesh, p["E"], p["E"] * ratio, p["nu"], p["thickness"])


def wall_load(mesh, p, effects, P_ratio=None):
    from ..shell import pressure_load

    ratio = (p["P_ratio"] if P_ratio is None else P_ratio) if "patch_pressure" in effects else None
    return pressure_load(mesh, p["turgor"], patch_ratio=ratio, ratio_of=p["ratio_of"],
                         atmospheric_offset=p["atm_offset"])


def _check_effects(scene, p):
    # E_ratio and P_ratio without their effect are refused by `Scene.resolve` (`registry.effect_params`)
    if p["geometry"] == "rect" and scene.effects & {"patch_material", "patch_pressure"}:
        raise ParameterError("parameter 'geometry' = 'rect': patch effects need geometry 'patch'")
    if "deflection_profiles" in scene.effects:  # its stiff profile has the mirrored ratio 2 - E_ratio (E = -50 at 2.5)
        from ..spec import specs
        from ..wall import WallParams

        lo = specs(WallParams)["E_ratio"].lo
        if not lo <= p["E_ratio"] <= 2.0 - lo:
            raise ParameterError(f"parameter 'E_ratio' = {p['E_ratio']:g}: scene '{scene.name}' also solves the mirrored "
                                 f"patch 2 - E_ratio, so E_ratio must be in [{lo:g}, {2.0 - lo:g}]")
    if "patch_pressure" in scene.effects:  # named as the scene's P_ratio, before pressure_load's own check
        from ..shell.loads import ATM, check_patch_loads

        check_patch_loads(p["turgor"], p["P_ratio"], ratio_of=p["ratio_of"], offset=ATM if p["atm_offset"] else 0.0)


def _options(p):
    from ..shell import NewtonOptions

    return NewtonOptions(rtol=p["newton_rtol"], solver=p["wall_solver"])


def _solve(mesh, material, load, p, x0=None):
    from ..shell import solve_shell

    return solve_shell(mesh, material, load, options=_options(p), x0=x0)


def radial_alignment_uniform(mesh, material, load, *, annulus=None, options=None):
    """The alignment metric for the *uniform* wall on the same mesh: background E/ν/t and background pressure.

    The background is the value outside the patch (`mesh.region == 0`). Returns `(alignment, solution)`.
    """
    from ..analysis.alignment import DEFAULT_ANNULUS
    from ..shell.stress import radial_alignment
    from ..shell import NewtonOptions, PressureLoad, ShellMaterial, solve_shell

    out = mesh.region == 0

    def bg(v):
        v = np.asarray(v)
        return float(v) if v.ndim == 0 else float(np.median(v[out]))

    umat = ShellMaterial(bg(material.E), bg(material.nu), bg(material.thickness))
    info = tuple((k, v) for k, v in load.info if k in ("turgor_MPa", "atmospheric_offset_MPa", "load_MPa", "ratio_of"))
    uload = PressureLoad(p=jnp.asarray(bg(load.p)), follower=False, info=info + (("path", "conservative"),))
    sol = solve_shell(mesh, umat, uload, options=options or NewtonOptions())
    return radial_alignment(mesh, sol, umat, annulus=annulus or DEFAULT_ANNULUS), sol


def _deflection(mesh, sol):
    w = np.asarray(sol.x)[:, 2]
    centre = np.zeros(2) if mesh.patch_center is None else np.asarray(mesh.patch_center)
    i0 = int(np.argmin(np.hypot(*(mesh.nodes - centre).T)))
    return float(w.max()), float(w[i0])


#: Validity of the St Venant–Kirchhoff law: it is a large-*rotation*, small-*strain* model. Beyond ~10 %
#: Green–Lagrange strain its stress–strain response is no longer a credible wall law (it softens unphysically in
#: compression and is linear in E where real walls stiffen), so a result there is flagged, not refused.
MAX_VALID_STRAIN = 0.10

#: A thin shell: the Kirchhoff kinematics (no transverse shear, no through-thickness stress) hold while the wall is
#: thin against its span. Beyond a tenth of the wall's smallest extent (2 µm on the paper's 20 µm wall, the
#: "plate limit" hard case) a result is flagged: at t = 100 µm (the range's top) the wall deflects 2.4e-6 µm,
#: its membrane stress is at round-off and its alignment moved between runs of one code from 0.84 to 0.87.
MAX_THICKNESS_RATIO = 0.1


def _max_strain(mesh, sol) -> float:
    """Largest principal Green–Lagrange membrane strain over the triangles (host numpy; F from the edge vectors)."""
    X, x, tri = np.asarray(mesh.nodes), np.asarray(sol.x), np.asarray(mesh.triangles)
    dX = np.stack([X[tri[:, 1]] - X[tri[:, 0]], X[tri[:, 2]] - X[tri[:, 0]]], axis=2)  # (T, 2, 2)
    dx = np.stack([x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]]], axis=2)  # (T, 3, 2)
    F = dx @ np.linalg.inv(dX)  # (T, 3, 2)
    Egl = 0.5 * (np.swapaxes(F, 1, 2) @ F - np.eye(2))
    return float(np.abs(np.linalg.eigvalsh(Egl)).max())


def _validity(mesh, sol, material) -> tuple[dict, str]:
    """Metrics `max_strain`, `annulus_compression` (patch walls) and `valid` (1/0), and a warning text when the
    result is physically dubious."""
    from ..shell.stress import annulus_compression

    strain, (w_max, _) = _max_strain(mesh, sol), _deflection(mesh, sol)
    extent = np.ptp(np.asarray(mesh.nodes), axis=0)
    problems, metrics = [], {"max_strain": strain}
    if mesh.patch_radius is not None:
        metrics["annulus_compression"] = compressed = annulus_compression(mesh, sol, material)
        if compressed > 0:
            problems.append(f"{100 * compressed:.3g} % of the alignment annulus is in compression (σ_rr or σ_θθ < 0, "
                            f"e.g. under a strongly negative ν): radial_alignment is no measure of direction there")
    if strain > MAX_VALID_STRAIN:
        problems.append(f"largest membrane strain {strain:.3g} exceeds the small-strain range of the "
                        f"St Venant-Kirchhoff law ({MAX_VALID_STRAIN:g})")
    thickness = float(np.max(np.asarray(material.thickness)))
    if thickness > MAX_THICKNESS_RATIO * float(extent.min()):
        problems.append(f"thickness {thickness:.3g} µm is more than {MAX_THICKNESS_RATIO:g} of the wall's width "
                        f"({float(extent.min()):.3g} µm): a block, not a thin shell (its membrane stresses and their "
                        f"direction are no measure)")
    if w_max > 0.5 * float(extent.min()):
        half = 0.5 * float(extent.min())
        problems.append(f"deflection {w_max:.3g} µm is larger than half the wall's width ({half:.3g} µm): "
                        "a balloon, not a wall")
    return {**metrics, "valid": float(not problems)}, "; ".join(problems)


def _profile(mesh, sol, xs):
    import matplotlib.tri as mtri

    w = np.asarray(sol.x)[:, 2]
    interp = mtri.LinearTriInterpolator(mtri.Triangulation(*mesh.nodes.T, mesh.triangles), w)
    return np.asarray(interp(xs, np.zeros_like(xs)).filled(np.nan))


def _stress_groups(mesh, sol, material, load):
    from ..shell import membrane_stresses, shell_system

    st = membrane_stresses(shell_system(mesh), sol.x, material)
    T = mesh.n_triangles
    return st, {
        "nodes": mesh.nodes, "nodes_deformed": np.asarray(sol.x), "triangles": mesh.triangles,
        "region": mesh.region, "displacement": np.asarray(sol.x) - np.column_stack([mesh.nodes, np.zeros(len(mesh.nodes))]),
        "sigma": np.asarray(st.sigma), "sigma_principal": np.asarray(st.sigma_principal),
        "sigma_directions": np.asarray(st.sigma_directions), "S_principal": np.asarray(st.S_principal),
        "E": np.broadcast_to(np.asarray(material.E), (T,)).copy(),
        "p": np.broadcast_to(np.asarray(load.p), (T,)).copy(),
    }


def _transverse(mesh, st):
    d = np.asarray(st.sigma_directions)[:, 0, :2]
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    a = mesh.areas
    cos2 = d[:, 1] ** 2 - d[:, 0] ** 2  # long axis is x
    return float(np.sum(a * (np.abs(d[:, 1]) > np.abs(d[:, 0]))) / a.sum()), float(np.sum(a * cos2) / a.sum())


def run_wall_scene(scene, p) -> SceneResult:
    """Run a `shell` scene (see `rhjax.scenes.registry`): returns metrics, fields and a figure."""
    from ..shell.stress import radial_alignment

    _check_effects(scene, p)
    tic = time.perf_counter()
    effects = scene.effects
    mesh = wall_mesh(p)
    material = wall_material(mesh, p, effects)
    load = wall_load(mesh, p, effects)
    sol = _solve(mesh, material, load, p)
    st, shell_group = _stress_groups(mesh, sol, material, load)
    w_max, w_center = _deflection(mesh, sol)
    metrics = {"w_max": w_max, "w_center": w_center, "newton_iterations": sol.iterations,
               "residual": sol.residual_norm, "load_steps": sol.load_steps, "energy": sol.energy}
    validity, warning = _validity(mesh, sol, material)
    metrics.update(validity)
    if warning:
        warnings.warn(f"scene {scene.name}: {warning}", stacklevel=2)
    metrics.update({k: v for k, v in load.info if isinstance(v, float) and k.endswith("ratio")})
    groups = {"shell": shell_group}
    extra = {}
    if p["geometry"] == "rect":
        metrics["transverse_fraction"], metrics["transverse_order"] = _transverse(mesh, st)
    else:
        metrics["radial_alignment"] = radial_alignment(mesh, sol, material)
        if effects & {"patch_material", "patch_pressure"}:
            metrics["radial_alignment_uniform"], uniform_sol = radial_alignment_uniform(mesh, material, load,
                                                                                        options=_options(p))
        else:
            metrics["radial_alignment_uniform"], uniform_sol = metrics["radial_alignment"], sol
        extra["uniform"] = uniform_sol
    if "deflection_profiles" in effects:
        xs = np.linspace(-p["size"] / 2, p["size"] / 2, 201)
        soft = _solve(mesh, wall_material(mesh, p, effects, p["E_ratio"]), load, p)
        stiff = _solve(mesh, wall_material(mesh, p, effects, 2.0 - p["E_ratio"]), load, p)
        groups["profiles"] = {"x": xs, "w_uniform": _profile(mesh, extra["uniform"], xs),
                              "w_soft": _profile(mesh, soft, xs), "w_stiff": _profile(mesh, stiff, xs)}
        metrics["w_center_soft"] = _deflection(mesh, soft)[1]
        metrics["w_center_stiff"] = _deflection(mesh, stiff)[1]
        metrics["w_center_uniform"] = _deflection(mesh, extra["uniform"])[1]
    if "pressure_sweep" in effects:
        groups["sweep"], sweep_metrics = _pressure_sweep(mesh, p, effects)
        metrics.update(sweep_metrics)
    metrics["wall_time"] = time.perf_counter() - tic
    metrics = metric_values(metrics)
    descriptions = SHELL_METRIC_DOC | METRIC_DOC_EXTRA
    # the solver that ran (SuperLU where PARDISO is missing), and the load: root attributes of the file
    notes = {"solver": sol.solver, "load": load.describe()}

    from ..plot import plot_wall

    # a partial, not a closure: it pickles, so `rhjax reproduce` can draw it in a helper process
    plot = functools.partial(plot_wall, mesh, shell_group, scene=scene, params=p, metrics=metrics, groups=groups)
    return SceneResult.of_scene(scene, p, metrics, groups, UNITS, descriptions, plot, mesh, warning, notes)


def _pressure_sweep(mesh, p, effects):
    from ..shell.stress import radial_alignment

    ratios = np.linspace(1.0, p["sweep_max"], p["sweep_points"])
    curves = {"uniform_material": [], "patch_material": []}
    for key, e_ratio in (("uniform_material", 1.0), ("patch_material", p["E_ratio"])):
        x0 = None
        for r in ratios:
            mat = wall_material(mesh, p, effects, e_ratio)
            sol = _solve(mesh, mat, wall_load(mesh, p, effects, r), p, x0=x0)
            x0 = sol.x
            curves[key].append(radial_alignment(mesh, sol, mat))
    a_u, a_p = (np.array(curves[k]) for k in ("uniform_material", "patch_material"))
    metrics = {"alignment_at_max_ratio_uniform": a_u[-1], "alignment_at_max_ratio_patch": a_p[-1],
               "P_ratio_crossing_patch": _crossing(ratios, a_p, 0.0)}
    return {"P_ratio": ratios, "alignment_uniform_material": a_u, "alignment_patch_material": a_p}, metrics


def _crossing(x, y, level):
    """First x where the piecewise-linear y(x) crosses `level` (NaN if it does not in range)."""
    s = np.sign(y - level)
    k = np.flatnonzero(s[:-1] * s[1:] <= 0)
    if not k.size:
        return float("nan")
    i = k[0]
    return float(x[i] + (level - y[i]) * (x[i + 1] - x[i]) / (y[i + 1] - y[i])) if y[i + 1] != y[i] else float(x[i])
