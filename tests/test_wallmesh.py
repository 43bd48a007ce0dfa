"""Meshes of the wall: quality, determinism, resolved patch circle, clamped outline."""

import numpy as np
import pytest

from rhjax.errors import MeshError, ParameterError
from rhjax.mesh.wall import DEFAULT_PATCH_RADIUS, MIN_ANGLE_BOUND, check_mesh, disc_mesh, min_angle, patch_mesh, rect_wall_mesh


def test_patch_mesh_quality_and_determinism():
    m1, m2 = patch_mesh.__wrapped__(h=1.5), patch_mesh.__wrapped__(h=1.5)
    assert np.array_equal(m1.nodes, m2.nodes) and np.array_equal(m1.triangles, m2.triangles)
    assert min_angle(m1) >= MIN_ANGLE_BOUND
    assert np.all(m1.areas > 0)  # CCW
    assert m1.patch_radius == DEFAULT_PATCH_RADIUS
    assert np.allclose(np.abs(m1.nodes).max(axis=0), 10.0)


def test_patch_circle_resolved_by_edges():
    m = patch_mesh(h=1.5)
    R = m.patch_radius
    inside = m.region == 1
    # The patch is exactly the inscribed polygon of the circle: its edges are mesh edges.
    # area of the patch = area of the inscribed polygon (edges on the circle), within the polygon error
    n_seg = int(np.ceil(2 * np.pi * R / (1.5 / 4.0)))
    poly = 0.5 * n_seg * R * R * np.sin(2 * np.pi / n_seg)
    assert np.isclose(m.areas[inside].sum(), poly, rtol=1e-9)
    r_in = np.hypot(*m.centroids[inside].T)
    assert r_in.max() < R and np.hypot(*m.centroids[~inside].T).min() > R * np.cos(np.pi / n_seg)


def test_grading_refines_near_circle_and_clamp():
    m = patch_mesh(h=1.5, grading=4.0)
    ell = np.sqrt(2 * m.areas)
    r = np.hypot(*m.centroids.T)
    near = np.abs(r - m.patch_radius) < 0.3
    far = (np.abs(r - 6.5) < 0.7)
    assert ell[near].mean() < 0.5 * ell[far].mean()


def test_outline_clamped_and_adjacency():
    m = patch_mesh(h=1.5)
    on = (np.abs(np.abs(m.nodes[:, 0]) - 10) < 1e-9) | (np.abs(np.abs(m.nodes[:, 1]) - 10) < 1e-9)
    assert np.array_equal(m.fixed, on)
    # across edge k (vertices k+1, k+2) lies a triangle made of that edge and `opposite[e, k]`, and its own
    # opposite across the same edge is vertex k of e (symmetric adjacency); -1 exactly on the outline
    tri = m.triangles
    by_vertices = {frozenset(map(int, t)): f for f, t in enumerate(tri)}
    for e in range(m.n_triangles):
        for k in range(3):
            a, b, o = int(tri[e, (k + 1) % 3]), int(tri[e, (k + 2) % 3]), int(m.opposite[e, k])
            if o < 0:
                assert m.fixed[a] and m.fixed[b], (e, k)
                continue
            assert o not in tri[e]
            f = by_vertices[frozenset((a, b, o))]
            kf = list(tri[f]).index(o)  # edge kf of f is the shared edge (a, b)
            assert m.opposite[f, kf] == tri[e, k], (e, k, f)


def test_rect_and_disc():
    r = rect_wall_mesh(80.0, 20.0, h=2.0)
    span = r.nodes.max(axis=0) - r.nodes.min(axis=0)
    assert span[0] / span[1] == pytest.approx(4.0) and r.patch_radius is None
    assert min_angle(r) >= MIN_ANGLE_BOUND
    d = disc_mesh(10.0, 1.0)
    assert np.allclose(np.hypot(*d.nodes[d.fixed].T), 10.0)
    assert min_angle(d) >= MIN_ANGLE_BOUND


def test_bad_inputs():
    with pytest.raises(ParameterError):
        patch_mesh(radius=11.0)
    with pytest.raises(ParameterError):
        patch_mesh(h=-1.0)
    m = patch_mesh(h=2.0)
    bad = type(m)(m.nodes, m.triangles[:, [0, 2, 1]], m.fixed, m.opposite, m.region, m.patch_center, m.patch_radius)
    with pytest.raises(MeshError):
        check_mesh(bad)
