"""What a scene costs before it runs: its wall's dofs from the mesh factories' own estimates, then memory and time
by `rhjax.resources` (`rop_cost`, `shell_cost`), and what scenes run in one process share (`program_group`).

Here, above both the meshes and the resources, so that `rhjax.resources` (which the mesh factories call for their
own memory check before meshing) imports no mesh and no scene.
"""

from __future__ import annotations

import dataclasses

from ..errors import ParameterError
from ..resources import COMPILE_SECONDS, Cost, rop_cost, rop_mesh_seconds, shell_cost

__all__ = ["program_group", "scene_cost", "scenes_cost", "wall_dofs"]


def wall_dofs(size: float | None = None, h: float = 1.0, grading: float = 4.0, *, length: float | None = None,
              width: float | None = None, **patch) -> int:
    """Estimated free dofs of a patch wall of side `size` (`patch`: `radius`, `annulus_ratio` of `patch_mesh`,
    its defaults if left out) or a `length × width` rectangle at mesh size `h` (`rhjax.mesh.wall.patch_free_dofs`,
    `rect_free_dofs`: the area integral of the factories' size field). The arguments are
    checked as the mesh factory checks them (`ParameterError`)."""
    # imported here: a ROP run never imports the wall mesh module (tests/test_scene_effects.py)
    from ..mesh.wall import patch_free_dofs, rect_free_dofs  # noqa: PLC0415

    if size is not None:
        return patch_free_dofs(size, h, grading, **patch)
    if length is None or width is None:
        raise ParameterError("wall_dofs: give the side 'size' of a patch wall, or 'length' and 'width' of a rectangle")
    if patch:
        raise ParameterError(f"wall_dofs: a rectangle has no patch, got {', '.join(sorted(patch))}")
    return rect_free_dofs(length, width, h, grading)


def scene_cost(scene, p) -> Cost:
    """Estimated cost of the scene `scene` with resolved parameters `p` (`Scene.resolve`)."""
    if scene.kind == "rop":
        auxin = str(p["auxin_method"]) if "auxin_transport" in scene.effects else "constant"
        return rop_cost(int(p["n_compartments"]), float(p["dt"]), float(p["t_max"]), str(p["solver"]), auxin)
    if scene.kind == "shell":
        solves = 1 + (1 if scene.effects - {"shell"} else 0) + (int(p["sweep_points"]) if "pressure_sweep" in
                                                               scene.effects else 0)
        solver = str(p.get("wall_solver", "auto"))
        if p["geometry"] == "rect":
            return shell_cost(wall_dofs(h=p["h"], grading=p["grading"], length=p["length"], width=p["width"]), solves,
                              solver=solver, grading=p["grading"])
        # the radius counts: the annulus R..1.5R is meshed at h/grading throughout
        return shell_cost(wall_dofs(p["size"], p["h"], p["grading"], radius=p["radius"]), solves, solver=solver,
                          grading=p["grading"])
    return rop_cost(int(p["n_compartments"]), solver=str(p.get("solver", "rk4"))) + shell_cost(
        wall_dofs(h=p["h"], grading=p["grading"], length=80.0, width=20.0), 2, grading=p["grading"])


def program_group(scene, p) -> tuple:
    """What a scene shares with the scenes of the same group: its mesh, hence its compiled programs (every wall
    scene on one mesh runs the same programs) or its cell mesh (`cell_mesh` is cached). A coupled scene is its
    own group."""
    if scene.kind == "shell":
        return ("wall",) + tuple(p.get(k) for k in ("geometry", "size", "h", "grading", "length", "width", "radius"))
    if scene.kind == "rop":
        return ("cell", p["n_compartments"], p["aspect"], p["mesh_seed"])
    return (scene.kind, scene.name)


def scenes_cost(scenes_and_params) -> Cost:
    """Cost of running several scenes in one process, one after the other (`rhjax reproduce`): the sum of
    `scene_cost`, except that a scene of a `program_group` seen before compiles nothing (wall) or builds no
    mesh (ROP)."""
    total, seen = None, set()
    for scene, p in scenes_and_params:
        c = scene_cost(scene, p)
        group = program_group(scene, p)
        if group in seen and scene.kind == "shell":
            c = dataclasses.replace(c, seconds=c.seconds - COMPILE_SECONDS)
        elif group in seen and scene.kind == "rop":
            c = dataclasses.replace(c, seconds=c.seconds - rop_mesh_seconds(int(p["n_compartments"])))
        seen.add(group)
        total = c if total is None else Cost(max(total.memory, c.memory), total.seconds + c.seconds, total.basis)
    return total
