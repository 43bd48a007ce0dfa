"""Polygonal compartment mesh of the outer membrane of a rectangular root epidermal cell.

The paper (Krupinski et al. 2016, §2.2) discretises the 2D outer membrane into 286 polygonal
compartments but does not publish the layout or the cell's size in its "length" units. Here the
compartments are a centroidal Voronoi tessellation (CVT, Lloyd's algorithm) of the rectangle
`[0, length] × [0, width]`, with `x` along the apical–basal axis (`x = 0` is the basal, rootward end,
where auxin enters; `x = length` is the apical end, where it leaves).

**Default size.** `width = 3.2` (so `length = 12.8` at aspect 4). With Table 1's Fig 2A auxin
parameters the auxin drop from source to sink is, in 1D, `ΔA ≈ s_in·h·L/D_a` (h the depth of the
source row): the default size is what gives the paper's ~20 % gradient with a one-row source and
a one-row sink (measured: see `tests/test_auxin.py`). It is also about one Turing wavelength
(~12 length units at A ≈ 1.1–1.3), which is what lets constant auxin A = 1.2 settle into one
central peak.

**The compartment count is part of the model, not only its resolution.** The source and the sink are rows of
compartments (`source_rows`, `sink_rows`) and the rates `s_in`, `s_out` act on each compartment of them, so a
finer mesh makes the source and sink rows thinner and the auxin input and the gradient smaller at the same
Table 1 rates (Fig 2A's auxin gradient `(max A − min A)/max A`: 0.300 / 0.206 / 0.173 / 0.129 at 120 / 286 / 500 /
1,000 compartments, and the ROP peak moves with it). The paper's results are for its 286 compartments; comparing
meshes at fixed rates compares different cells. To refine at a fixed source, multiply `s_in` and `s_out` by
`h₂₈₆ / h_N`, the ratio of the compartments' sizes `h = sqrt(width·length/N)` (the row's depth): the gradient
is then 0.217 / 0.206 / 0.216 / 0.217 at the same counts (measured on the default cell).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import scipy.spatial

from ..errors import MeshError, cached, check_call, check_int, check_real

DEFAULT_WIDTH = 3.2


@dataclasses.dataclass(frozen=True, eq=False)
class CellMesh:
    """A polygonal compartment mesh of a rectangular cell (numpy arrays, static connectivity).

    **Fields:**

    - `length`, `width`: the rectangle `[0, length] × [0, width]` in the paper's "length" units.
    - `vertices`: `(V, 2)` polygon corner coordinates.
    - `poly_vertices`, `poly_offsets`: compartment `i` is the polygon
      `vertices[poly_vertices[poly_offsets[i]:poly_offsets[i+1]]]`, corners counter-clockwise,
      not repeated at the end (a CSR-style ragged array; `poly_offsets` has `N + 1` entries).
    - `centroids`: `(N, 2)` polygon centroids; `area`: `(N,)` polygon areas.
    - `edges`: `(E, 2)` neighbour pairs `i < j` sharing a wall; `edge_length`: `(E,)` length of that
      wall; `edge_distance`: `(E,)` distance between the two centroids.
    - `boundary`: `(N,)` bool, the compartment has a wall on the cell outline ("has the background as
      a neighbour", paper §2.2); `boundary_length`: `(N,)` length of that outline wall.
    - `source`: `(N,)` bool, basal compartments (`x ≈ 0`) where auxin is produced;
      `sink`: `(N,)` bool, apical compartments (`x ≈ length`) where auxin is degraded.
    """

    length: float
    width: float
    vertices: np.ndarray
    poly_vertices: np.ndarray
    poly_offsets: np.ndarray
    centroids: np.ndarray
    area: np.ndarray
    edges: np.ndarray
    edge_length: np.ndarray
    edge_distance: np.ndarray
    boundary: np.ndarray
    boundary_length: np.ndarray
    source: np.ndarray
    sink: np.ndarray

    @property
    def n(self) -> int:
        """Number of compartments."""
        return int(self.area.shape[0])

    def polygon(self, i: int) -> np.ndarray:
        """Corner coordinates `(K, 2)` of compartment `i`, counter-clockwise."""
        return self.vertices[self.poly_vertices[self.poly_offsets[i] : self.poly_offsets[i + 1]]]


def _polygon_area_centroid(pts: np.ndarray) -> tuple[float, np.ndarray]:
    x, y = pts[:, 0], pts[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = 0.5 * cross.sum()
    cx = ((x + xn) * cross).sum() / (6.0 * a)
    cy = ((y + yn) * cross).sum() / (6.0 * a)
    return a, np.array([cx, cy])


def _voronoi(points: np.ndarray, length: float, width: float) -> scipy.spatial.Voronoi:
    # Mirroring the generators across the four sides makes every original cell finite and clips it
    # exactly to the rectangle: the bisector of a point and its mirror image is the side itself.
    x, y = points[:, 0], points[:, 1]
    mirrors = [
        np.column_stack([-x, y]),
        np.column_stack([2 * length - x, y]),
        np.column_stack([x, -y]),
        np.column_stack([x, 2 * width - y]),
    ]
    return scipy.spatial.Voronoi(np.vstack([points, *mirrors]))


def _cells(vor, n):
    """Polygons (as vertex index lists, CCW) of the first n generators."""
    polys = []
    for i in range(n):
        region = vor.regions[vor.point_region[i]]
        if -1 in region or len(region) < 3:
            raise MeshError(f"Voronoi cell {i} is unbounded or degenerate")
        idx = np.asarray(region)
        pts = vor.vertices[idx]
        # scipy does not promise an orientation; sort corners by angle about their mean (cells convex).
        c = pts.mean(axis=0)
        order = np.argsort(np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0]))
        polys.append(idx[order])
    return polys


def _lloyd(points, length, width, iterations):
    n = points.shape[0]
    for _ in range(iterations):
        vor = _voronoi(points, length, width)
        # scipy lists each region's corners cyclically (either orientation); the centroid formula
        # below is orientation-independent, so no sorting is needed inside the loop.
        regions = [vor.regions[r] for r in vor.point_region[:n]]
        idx = np.concatenate(regions)
        starts = np.concatenate([[0], np.cumsum([len(r) for r in regions])[:-1]])
        nxt = np.arange(idx.size) + 1
        ends = np.concatenate([starts[1:], [idx.size]])
        nxt[ends - 1] = starts
        p, q = vor.vertices[idx], vor.vertices[idx[nxt]]
        cross = p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]
        a = np.add.reduceat(cross, starts)
        cx = np.add.reduceat((p[:, 0] + q[:, 0]) * cross, starts) / (3.0 * a)
        cy = np.add.reduceat((p[:, 1] + q[:, 1]) * cross, starts) / (3.0 * a)
        points = np.column_stack([cx, cy])
    return points


def _relaxed_generators(n, length, width, seed, iterations):
    """The Lloyd-relaxed generators of `cell_mesh`, from rhjax's disk cache when a previous process made them.

    The relaxation is most of a mesh's cost (200 sweeps: 3.2 s at 286 compartments, 13 s at 1,000, 46 s at
    3,000) and deterministic, so it is kept as a `.npy` of the generators in `~/.cache/rhjax/cell_mesh`, named by
    a digest of the arguments, the numpy and scipy versions (Qhull's rounding) and the code of `_lloyd` and
    `_voronoi` (a change to either is a new name). A file that is unreadable or not a plausible answer (shape,
    finite, inside the cell) is ignored and recomputed; no cache with `RHJAX_NO_CACHE=1`.
    """
    import hashlib
    import inspect

    from ..cache import cache_root

    rng = np.random.default_rng(seed)
    start = rng.uniform(size=(n, 2)) * np.array([length, width])
    root = cache_root()
    if root is None or iterations == 0:
        return _lloyd(start, length, width, iterations)
    code = "".join(inspect.getsource(f) for f in (_lloyd, _voronoi)).encode()
    key = hashlib.sha256(repr((n, float(length), float(width), seed, iterations, np.__version__,
                               scipy.__version__)).encode() + code + start.tobytes()).hexdigest()[:32]
    path = Path(root) / "cell_mesh" / f"lloyd-{key}.npy"
    try:
        points = np.load(path, allow_pickle=False)
        if (points.shape == (n, 2) and np.all(np.isfinite(points)) and np.all(points >= 0)
                and np.all(points <= np.array([length, width]))):
            return points
    except (OSError, ValueError, EOFError):  # missing, unreadable, foreign or empty (np.load: EOFError)
        pass
    points = _lloyd(start, length, width, iterations)
    try:
        from ..io import atomic_path

        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.save(fh, points, allow_pickle=False)
    except Exception:  # a read-only or full cache folder costs the next process the relaxation, nothing else
        pass
    return points


def _rows(mesh_adj: list[set[int]], seed_mask: np.ndarray, rows: int) -> np.ndarray:
    """Compartments within `rows - 1` neighbour steps of `seed_mask` (row 1 = the seed itself)."""
    mask = seed_mask.copy()
    frontier = set(np.flatnonzero(mask))
    for _ in range(rows - 1):
        frontier = {j for i in frontier for j in mesh_adj[i] if not mask[j]}
        if not frontier:  # every compartment reached: more rings add nothing
            break
        mask[list(frontier)] = True
    return mask


@cached(maxsize=32)
def cell_mesh(
    n_compartments: int = 286,
    aspect: float = 4.0,
    width: float = DEFAULT_WIDTH,
    seed: int = 0,
    lloyd_iterations: int = 200,
    source_rows: int = 1,
    sink_rows: int = 1,
) -> CellMesh:
    """Centroidal Voronoi mesh of the rectangle `[0, aspect·width] × [0, width]`.

    Deterministic: the same arguments give the same mesh (results are cached in the process; arrays are
    read-only), and the Lloyd relaxation, most of its cost, is kept on disk for the next process
    (`~/.cache/rhjax/cell_mesh`; `RHJAX_NO_CACHE=1` turns it off).

    **Main arguments:**

    - `n_compartments`: number of polygons (paper: 286). At least 16. It sets the depth of the one-row source
      and sink too, so results at fixed rates change with it (module docstring).
    - `aspect`: `length / width`, > 0 (default 4: an elongated trichoblast).
    - `width`: cell width in the paper's "length" units (default 3.2; see the module docstring).

    **Other arguments:**

    - `seed`: seed of the uniform random initial generators.
    - `lloyd_iterations`: Lloyd relaxation sweeps towards a CVT (≥ 0; 200 makes the cells
      near-regular hexagons, see the quality check in `tests/test_cellmesh.py`).
    - `source_rows`, `sink_rows`: auxin source = the compartments with a wall on the basal side
      (`x = 0`) plus `source_rows − 1` further rings of neighbours; sink likewise at `x = length`.

    **Returns:** a `CellMesh`. Raises `ParameterError` on bad arguments and `MeshError` if the
    tessellation fails its quality check.
    """
    n = check_int("n_compartments", n_compartments, 16, 200_000)
    aspect = check_real("aspect", aspect, 0.0, 1e3, lo_open=True)
    # a scale-free tessellation, but Qhull and the Lloyd sweeps work in absolute coordinates: 1e-300 is lost to
    # round-off and 1e308 overflows, so the width keeps to a range of well-scaled floats
    width = check_real("width", width, 1e-6, 1e6)
    seed = check_int("seed", seed, 0)
    iters = check_int("lloyd_iterations", lloyd_iterations, 0, 100_000)
    # at most one ring per compartment (source_rows = 1e8 looped on an empty frontier; found by probing)
    src_rows = check_int("source_rows", source_rows, 1, n)
    snk_rows = check_int("sink_rows", sink_rows, 1, n)
    length = aspect * width
    if min(length, width) ** 2 < 4.0 * length * width / n:
        raise MeshError(
            f"aspect {aspect:g} with {n} compartments leaves fewer than ~2 compartments across the "
            "narrow side; use a smaller aspect ratio or more compartments"
        )

    points = _relaxed_generators(n, length, width, seed, iters)
    vor = _voronoi(points, length, width)
    polys = _cells(vor, n)

    # Keep only the vertices used by the cells, merging copies closer than a rounding tolerance
    # and snapping to the outline so that boundary walls lie exactly on it.
    tol = 1e-9 * max(length, width)
    used = np.unique(np.concatenate(polys))
    v = vor.vertices[used].copy()
    for k, hi in ((0, length), (1, width)):
        v[np.abs(v[:, k]) < tol, k] = 0.0
        v[np.abs(v[:, k] - hi) < tol, k] = hi
    key = np.round(v / tol).astype(np.int64)
    _, uniq_idx, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    remap = np.full(vor.vertices.shape[0], -1, dtype=np.int64)
    remap[used] = inverse
    vertices = v[uniq_idx]
    cell_polys = []
    for p in polys:
        q = remap[p]
        cell_polys.append(q[q != np.roll(q, 1)])  # drop corners merged into their predecessor
    poly_offsets = np.concatenate([[0], np.cumsum([len(p) for p in cell_polys])]).astype(np.int64)
    poly_vertices = np.concatenate(cell_polys).astype(np.int64)

    area = np.empty(n)
    centroids = np.empty((n, 2))
    for i, p in enumerate(cell_polys):
        area[i], centroids[i] = _polygon_area_centroid(vertices[p])

    edges, edge_length = [], []
    boundary_length = np.zeros(n)
    for (i, j), rv in zip(vor.ridge_points, vor.ridge_vertices):
        if i >= n and j >= n:
            continue
        ell = float(np.linalg.norm(vor.vertices[rv[0]] - vor.vertices[rv[1]])) if -1 not in rv else 0.0
        if ell <= tol:
            continue
        if i < n and j < n:
            edges.append((min(i, j), max(i, j)))
            edge_length.append(ell)
        else:
            boundary_length[min(i, j)] += ell
    edges = np.asarray(edges, dtype=np.int64)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    edges, edge_length = edges[order], np.asarray(edge_length)[order]
    edge_distance = np.linalg.norm(centroids[edges[:, 1]] - centroids[edges[:, 0]], axis=1)
    boundary = boundary_length > tol

    adj = [set() for _ in range(n)]
    for i, j in edges:
        adj[i].add(j)
        adj[j].add(i)

    def has_wall_at(x):  # two corners on the line x = const means a wall there
        return np.array([np.sum(vertices[p, 0] == x) >= 2 for p in cell_polys])

    source = _rows(adj, has_wall_at(0.0), src_rows)
    sink = _rows(adj, has_wall_at(length), snk_rows)

    _check_quality(n, length, width, area, edges, edge_length, edge_distance, boundary_length, source, sink)
    arrays = dict(
        vertices=vertices, poly_vertices=poly_vertices, poly_offsets=poly_offsets, centroids=centroids,
        area=area, edges=edges, edge_length=edge_length, edge_distance=edge_distance, boundary=boundary,
        boundary_length=boundary_length, source=source, sink=sink,
    )
    for a in arrays.values():
        a.setflags(write=False)
    return CellMesh(length=float(length), width=float(width), **arrays)


def _check_quality(n, length, width, area, edges, edge_length, edge_distance, boundary_length, source, sink):
    rel = 1e-9
    if not np.all(area > 0):
        raise MeshError("a compartment has non-positive area (inverted or degenerate polygon)")
    if abs(area.sum() - length * width) > rel * length * width:
        raise MeshError(f"compartments cover {area.sum():.12g}, not the cell area {length * width:.12g}")
    perimeter = 2 * (length + width)
    if abs(boundary_length.sum() - perimeter) > 1e-7 * perimeter:
        raise MeshError(f"outline walls sum to {boundary_length.sum():.12g}, not the perimeter {perimeter:.12g}")
    if np.any(edge_distance <= 0):
        raise MeshError("two neighbouring compartments share a centroid")
    if np.unique(np.concatenate([edges[:, 0], edges[:, 1]])).size != n:
        raise MeshError("a compartment has no neighbour")
    if source.sum() == 0 or sink.sum() == 0 or np.any(source & sink):
        raise MeshError("source and sink sets must be non-empty and disjoint; use fewer rows")


def outline_sides(mesh: CellMesh) -> dict[str, np.ndarray]:
    """Which compartments have a wall on each side of the rectangle: `{"basal": x = 0, "apical": x = length,
    "lower": y = 0, "upper": y = width}`, each an `(N,)` bool array (a wall: two polygon corners on that side).

    For a boundary loss on some edges only, e.g. `rop_system(..., boundary=sides["lower"] | sides["upper"])`
    (`solve_rop(..., boundary=...)`); their union is `mesh.boundary`.
    """
    check_call("outline_sides", mesh=(mesh, CellMesh))
    tol = 1e-7 * max(mesh.length, mesh.width)
    lines = {"basal": (0, 0.0), "apical": (0, mesh.length), "lower": (1, 0.0), "upper": (1, mesh.width)}
    out = {}
    for side, (axis, value) in lines.items():
        on = np.abs(mesh.vertices[:, axis] - value) <= tol
        counts = np.add.reduceat(on[mesh.poly_vertices].astype(int), mesh.poly_offsets[:-1])
        out[side] = counts >= 2
    return out
