"""Export result files to ParaView (VTU / XDMF through meshio).

Works from any rhjax HDF5 result: the compartment polygons of a ROP run (cell data: every
per-compartment array of the `rop` group) and the deformed wall of a shell run (point data:
per-node arrays; cell data: per-element arrays of the `shell` group).
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from .errors import ParameterError


def _cell_data(group, n_cells):
    data = {}
    for k, d in group.items():
        if isinstance(d, h5py.Dataset) and d.ndim >= 1 and d.shape[0] == n_cells:
            data[k] = [np.asarray(d[()], float).reshape(n_cells, -1).squeeze()]
    return data


def export_paraview(h5_path: str | Path, out: str | Path | None = None) -> list[Path]:
    """Write the meshes and fields of `h5_path` as `.vtu` (or `.xdmf`, by `out`'s suffix).

    Returns the files written (one per mesh found in the file: cell membrane, wall).
    """
    import meshio

    h5_path = Path(h5_path)
    if not h5_path.exists():
        raise ParameterError(f"parameter 'file' = {str(h5_path)!r}: no such file")
    out = Path(out) if out else h5_path.with_suffix(".vtu")
    written = []
    with h5py.File(h5_path, "r") as f:
        if "mesh" in f and "poly_offsets" in f["mesh"]:
            m = f["mesh"]
            verts = np.column_stack([m["vertices"][()], np.zeros(len(m["vertices"]))])
            off, pv = m["poly_offsets"][()], m["poly_vertices"][()]
            polys = [pv[a:b] for a, b in zip(off[:-1], off[1:])]
            # meshio groups polygons of equal size into one block; keep the original order by
            # emitting one block per compartment-size run.
            blocks, order = [], []
            for size in sorted({len(p) for p in polys}):
                ids = [i for i, p in enumerate(polys) if len(p) == size]
                blocks.append(("polygon" if size > 4 else {3: "triangle", 4: "quad"}[size],
                               np.array([polys[i] for i in ids])))
                order.append(ids)
            cell_data = {}
            for gname in ("rop", "mesh"):
                if gname in f:
                    for k, v in _cell_data(f[gname], len(polys)).items():
                        arr = v[0]
                        cell_data[k] = [arr[ids] for ids in order]
            path = out if "shell" not in f else out.with_name(out.stem + "_membrane" + out.suffix)
            meshio.write(path, meshio.Mesh(verts, blocks, cell_data=cell_data))
            written.append(path)
        if "shell" in f:
            s = f["shell"]
            tri = s["triangles"][()]
            pts = s["nodes_deformed"][()] if "nodes_deformed" in s else np.column_stack(
                [s["nodes"][()], np.zeros(len(s["nodes"]))])
            point_data = {k: s[k][()] for k in s if isinstance(s[k], h5py.Dataset)
                          and s[k].shape[:1] == (len(pts),) and k not in ("nodes", "nodes_deformed")}
            cell_data = {k: [v[0]] for k, v in _cell_data(s, len(tri)).items() if k != "triangles"}
            path = out if "mesh" not in f or "poly_offsets" not in f["mesh"] else out.with_name(
                out.stem + "_wall" + out.suffix)
            meshio.write(path, meshio.Mesh(pts, [("triangle", tri)], point_data=point_data, cell_data=cell_data))
            written.append(path)
    if not written:
        raise ParameterError(f"file {str(h5_path)!r} holds no mesh group rhjax can export")
    return written
