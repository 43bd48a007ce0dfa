"""Export result files to ParaView (VTU / XDMF through meshio).

Works from any rhjax HDF5 result: the compartment polygons of a ROP run (cell data: every
per-compartment array of the `rop` group) and the deformed wall of a shell run (point data:
per-node arrays; cell data: per-element arrays of the `shell` group).

The file is read through `rhjax.io` (a missing, truncated or foreign file is a `FileError`) and its
meshes are checked before anything is written: polygon offsets that do not partition the vertex list,
vertex or node indices out of range, a wall without triangles are refused with the reason (`MeshError`).
Each output is written atomically: an earlier export is replaced only by a complete one.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from .errors import FileError, MeshError, ParameterError
from .io import atomic_path, check_writable, open_h5, reading

#: Output formats by suffix (meshio writes each; VTU is ParaView's native unstructured grid).
FORMATS = {".vtu": "vtu", ".xdmf": "xdmf", ".vtk": "vtk"}


def _cell_data(group, n_cells):
    data = {}
    if n_cells == 0:  # no cells, no cell data (reshape(0, -1) fails); the mesh check names the empty mesh
        return data
    for k, d in group.items():
        if isinstance(d, h5py.Dataset) and d.ndim >= 1 and d.shape[0] == n_cells:
            data[k] = [np.asarray(d[()], float).reshape(n_cells, -1).squeeze()]
    return data


def _two_columns_for_paraview(cell_data: dict) -> dict:
    """Arrays of two components as ParaView reads them: a position in the plane (`centroids`) as a 3-vector with
    z = 0, a pair of values (principal stresses) as two scalars `NAME_1`, `NAME_2`, each colourable on its own.
    A 2-component array reads as a vector, and VTK's legacy format takes none (meshio padded it with a warning)."""
    out = {}
    for k, blocks in cell_data.items():
        if blocks[0].ndim != 2 or blocks[0].shape[1] != 2:
            out[k] = blocks
        elif k == "centroids":
            out[k] = [np.column_stack([b, np.zeros(len(b))]) for b in blocks]
        else:
            out[f"{k}_1"], out[f"{k}_2"] = [b[:, 0] for b in blocks], [b[:, 1] for b in blocks]
    return out


def _indices(path, name, a, n_points, ndim):
    """`a` as an integer index array of `ndim` dims into `n_points` points, or a `MeshError` saying why not."""
    a = np.asarray(a)
    if a.ndim != ndim or not np.issubdtype(a.dtype, np.integer):
        raise MeshError(f"{path}: '{name}' must be {ndim}-D integer indices, found shape {a.shape}, dtype {a.dtype}")
    if a.size and (a.min() < 0 or a.max() >= n_points):
        raise MeshError(f"{path}: '{name}' indexes points {a.min()}..{a.max()}, but there are {n_points} points")
    return a


def _membrane(path, f):
    """Vertices, polygon blocks (one per polygon size, order kept) and cell data of the membrane mesh."""
    with reading(path, "group 'mesh'"):
        m = f["mesh"]
        verts = np.asarray(m["vertices"][()], float)
        off, pv = m["poly_offsets"][()], m["poly_vertices"][()]
    if verts.ndim != 2 or verts.shape[1] != 2:
        raise MeshError(f"{path}: 'mesh/vertices' must have shape (N, 2), found {verts.shape}")
    pv = _indices(path, "mesh/poly_vertices", pv, len(verts), 1)
    off = np.asarray(off)
    if off.ndim != 1 or not np.issubdtype(off.dtype, np.integer):  # float offsets cannot slice (raw TypeError)
        raise MeshError(f"{path}: 'mesh/poly_offsets' must be 1-D integer indices, found shape {off.shape}, "
                        f"dtype {off.dtype}")
    if (off.ndim != 1 or len(off) < 2 or off[0] != 0 or off[-1] != len(pv) or np.any(np.diff(off) < 3)):
        raise MeshError(f"{path}: 'mesh/poly_offsets' must rise from 0 to len(poly_vertices) = {len(pv)} in steps "
                        f"of at least 3 (one polygon each); found {len(off)} offsets from {off[:1]} to {off[-1:]}")
    polys = [pv[a:b] for a, b in zip(off[:-1], off[1:])]
    # meshio groups polygons of equal size into one block; keep the original order by one block per size
    blocks, order = [], []
    for size in sorted({len(p) for p in polys}):
        ids = [i for i, p in enumerate(polys) if len(p) == size]
        blocks.append(("polygon" if size > 4 else {3: "triangle", 4: "quad"}[size], np.array([polys[i] for i in ids])))
        order.append(ids)
    cell_data = {}
    for gname in ("rop", "mesh"):
        if gname in f:
            with reading(path, f"group '{gname}'"):
                for k, v in _cell_data(f[gname], len(polys)).items():
                    cell_data[k] = [v[0][ids] for ids in order]
    return np.column_stack([verts, np.zeros(len(verts))]), blocks, _two_columns_for_paraview(cell_data)


def _wall(path, f):
    """Points, triangles, point data and cell data of the (deformed) wall."""
    with reading(path, "group 'shell'"):
        s = f["shell"]
        if "triangles" not in s or ("nodes" not in s and "nodes_deformed" not in s):
            raise MeshError(f"{path}: group 'shell' has no wall mesh (it needs 'triangles' and 'nodes')")
        tri = s["triangles"][()]
        pts = s["nodes_deformed"][()] if "nodes_deformed" in s else np.column_stack(
            [s["nodes"][()], np.zeros(len(s["nodes"]))])
        pts = np.asarray(pts, float)
        point_data = {k: s[k][()] for k in s if isinstance(s[k], h5py.Dataset)
                      and s[k].shape[:1] == (len(pts),) and k not in ("nodes", "nodes_deformed")}
        cell_data = {k: [v[0]] for k, v in _cell_data(s, len(tri)).items() if k != "triangles"}
    directions = cell_data.pop("sigma_directions", None)
    if directions is not None and directions[0].shape[1:] == (6,):  # (T, 2, 3) flattened: two 3-vectors, not
        # one 6-component array (which ParaView reads as a symmetric tensor)
        cell_data["sigma_direction_1"] = [directions[0][:, :3]]
        cell_data["sigma_direction_2"] = [directions[0][:, 3:]]
    elif directions is not None:
        cell_data["sigma_directions"] = directions
    tri = _indices(path, "shell/triangles", tri, len(pts), 2)
    if tri.shape[1] != 3 or len(tri) == 0:
        raise MeshError(f"{path}: 'shell/triangles' must have shape (T, 3) with T > 0, found {tri.shape}")
    return pts, tri, point_data, _two_columns_for_paraview(cell_data)


def output_paths(h5_path: str | Path, out: str | Path | None = None) -> tuple[Path, Path, Path]:
    """`(single, membrane, wall)`: the file `export_paraview(h5_path, out)` writes for a result with one mesh (`out`,
    default next to the input as `.vtu`), and the two it writes for one with both a membrane and a wall
    (`OUT_membrane`, `OUT_wall`, same suffix)."""
    out = Path(out) if out is not None else Path(h5_path).with_suffix(".vtu")
    return out, out.with_name(out.stem + "_membrane" + out.suffix), out.with_name(out.stem + "_wall" + out.suffix)


def export_paraview(h5_path: str | Path, out: str | Path | None = None) -> list[Path]:
    """Write the meshes and fields of `h5_path` as `.vtu` (or `.xdmf`, `.vtk`, by `out`'s suffix).

    **Main arguments:**

    - `h5_path`: an rhjax result file (`rhjax run`, `SceneResult.save`).
    - `out`: output file; default next to the input, `.vtu`. With both a membrane and a wall in the file,
      two files are written, `OUT_membrane.vtu` and `OUT_wall.vtu`. XDMF holds walls only (meshio writes no
      polygon cells to it); the input file is never overwritten.

    Returns the files written. Raises `FileError` (unreadable input, unwritable output), `MeshError`
    (inconsistent mesh), `ParameterError` (unknown output format, nothing to export).
    """
    import meshio

    h5_path = Path(h5_path)
    if out is not None and str(out) == "":  # an empty --out is a mistake, not a request for the default
        raise FileError("cannot write '': the file name is empty")
    out, membrane_path, wall_path = output_paths(h5_path, out)
    if out.suffix.lower() not in FORMATS:
        raise ParameterError(f"--out {str(out)!r}: unknown format '{out.suffix}'; use one of {', '.join(FORMATS)}")
    meshes = []
    with open_h5(h5_path) as f:
        with reading(h5_path, "its groups"):
            has_membrane = "mesh" in f and "poly_offsets" in f["mesh"]
            has_wall = "shell" in f
        if has_membrane:
            verts, blocks, cell_data = _membrane(h5_path, f)
            path = out if not has_wall else membrane_path
            meshes.append((path, meshio.Mesh(verts, blocks, cell_data=cell_data)))
        if has_wall:
            pts, tri, point_data, cell_data = _wall(h5_path, f)
            path = out if not has_membrane else wall_path
            meshes.append((path, meshio.Mesh(pts, [("triangle", tri)], point_data=point_data, cell_data=cell_data)))
    if not meshes:  # found by probing: the message named no group, so nobody could tell what the file lacked
        raise ParameterError(f"file {str(h5_path)!r} holds no mesh rhjax can export: it needs a group 'mesh' with "
                             f"'poly_offsets' (a cell membrane, of a ROP or coupled result) or a group 'shell' (a wall)")
    if has_membrane and FORMATS[out.suffix.lower()] == "xdmf":  # meshio's XDMF writer has no polygon cells
        raise ParameterError(f"--out {str(out)!r}: XDMF cannot hold the membrane's polygonal compartments; "
                             "export this file as .vtu or .vtk")
    for path, _ in meshes:  # every output checked before the first is written
        if path.exists() and path.resolve() == h5_path.resolve():
            raise FileError(f"cannot write {path}: it is the input file; name the export another file")
        check_writable(path)
    for path, mesh in meshes:
        fmt = FORMATS[path.suffix.lower()]
        # XDMF inline (XML): its default HDF5 side file would be named after the temporary, and `NAME.h5`
        # could be the result file itself
        kw = {"data_format": "XML"} if fmt == "xdmf" else {}
        with atomic_path(path) as tmp:
            meshio.write(tmp, mesh, file_format=fmt, **kw)
    return [path for path, _ in meshes]
