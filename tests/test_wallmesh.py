"""Meshes of the wall: quality, determinism, resolved patch circle, clamped outline."""

import dataclasses

import numpy as np
import pytest

from rhjax.errors import MeshError, ParameterError
from rhjax.mesh.wall import (DEFAULT_PATCH_RADIUS, MIN_ANGLE_BOUND, check_mesh, disc_mesh, min_angle, patch_mesh,
                             rect_wall_mesh, square_plate_mesh)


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


# ------------------------------------------------------------------ found by probing (second round, 2026-12)


def test_a_circle_almost_on_another_is_refused_before_meshing():
    """Two circles closer than an edge are resolved by triangles as small as the gap all around them:
    annulus_ratio = 1.00001 (h = 5) meshed 8.2 M dofs in 88 s, disc_mesh(10, h=2, patch_radius=9.99999) ran past
    100 s. The gap must hold one edge: of the patch circle (2π·2.5/16 = 0.982 µm here), or h/grading to the rim."""
    with pytest.raises(ParameterError, match=r"parameter 'annulus_ratio' = 1.3: the annulus circle must lie at least "
                                             r"one edge of the patch circle \(0.982 µm\) outside it, so annulus_ratio "
                                             r"must be in \[1.393, 3.5\)"):
        patch_mesh(20.0, 2.5, h=5.0, annulus_ratio=1.3)
    with pytest.raises(ParameterError, match=r"parameter 'annulus_ratio' = 1.00001"):
        patch_mesh(20.0, 2.5, h=5.0, annulus_ratio=1.00001)
    assert patch_mesh(20.0, 2.5, h=5.0, annulus_ratio=1.4).n_free_dofs == 552  # one edge apart: meshed
    with pytest.raises(ParameterError, match=r"parameter 'patch_radius' = 8.5: the patch circle must lie one edge "
                                             r"h/grading inside the rim, patch_radius in \(0, 8\)"):
        disc_mesh(10.0, h=2.0, patch_radius=8.5)
    with pytest.raises(ParameterError, match=r"parameter 'patch_radius' = 9.99999"):
        disc_mesh(10.0, h=2.0, patch_radius=9.99999)


@pytest.mark.parametrize("make, like", [
    (lambda s: patch_mesh(1e-5 * s, 1e-6 * s, h=1e-6 * s), lambda: patch_mesh(10.0, 1.0, h=1.0)),
    (lambda s: rect_wall_mesh(1e-5 * s, 4e-6 * s, h=1e-6 * s), lambda: rect_wall_mesh(10.0, 4.0, h=1.0)),
    (lambda s: disc_mesh(1e-5 * s, h=1e-6 * s), lambda: disc_mesh(10.0, h=1.0)),
])
@pytest.mark.parametrize("scale", [1.0, 1e-90, 1e12])
def test_walls_of_any_size_mesh_like_a_micrometre_one(make, like, scale):
    """At 1e-5 µm Triangle was handed `a0.000000000000` (its area switch reads fixed-point decimals only), printed
    "Maximum area must be greater than zero" and failed with a raw RuntimeError: far from 1 µm it now meshes in
    units of h, so the mesh is that of the µm wall, scaled."""
    m, ref = make(scale), like()
    assert min_angle(m) >= MIN_ANGLE_BOUND and np.all(m.areas > 0)
    assert abs(m.n_free_dofs - ref.n_free_dofs) <= 0.05 * ref.n_free_dofs, (m.n_free_dofs, ref.n_free_dofs)
    assert m.areas.sum() == pytest.approx(ref.areas.sum() * (1e-6 * scale) ** 2, rel=1e-9)


def test_sizes_beyond_double_precision_are_refused_by_name():
    # a size of 1e-160 failed in a NaN, 1e160 overflowed, a patch radius 1e-20 of the wall inside Triangle
    for size in (2e-159, 2e161):
        with pytest.raises(ParameterError, match=r"parameter 'size' = .*: must be in \[1e-100, 1e\+100\]"):
            patch_mesh(size, size / 8, h=size / 20)
    with pytest.raises(ParameterError, match=r"parameter 'radius' = 1e-20: a circle below 1e-12 of the wall's size 20 "
                                             r"is finer than Triangle resolves, radius in \[2e-11, 8.75\)"):
        patch_mesh(20.0, 1e-20, h=5.0)
    with pytest.raises(ParameterError, match=r"parameter 'radius' = 1e-300: must be in \[1e-100, 1e\+100\]"):
        disc_mesh(1e-300, h=1e-301)
    assert patch_mesh(20.0, 1e-9, h=5.0).patch_radius == 1e-9  # a tiny patch (probed) still meshes


def test_check_mesh_names_what_is_wrong_with_a_hand_built_mesh():
    """Found by probing: a list field or a non-mesh was an AttributeError; every node fixed left nothing to solve
    (a raw error in the solver's reduction); integer `fixed` counted every node as free (~1 is -2)."""
    plate = square_plate_mesh(4)
    cases = [
        (dict(fixed=plate.fixed.tolist()), r"field 'fixed' must be a numpy array, got list"),
        (dict(nodes=plate.nodes.tolist()), r"field 'nodes' must be a numpy array, got list"),
        (dict(fixed=np.ones(plate.n_nodes, bool)), r"every one of its 25 nodes is fixed, so there is nothing to solve"),
        (dict(fixed=np.zeros(plate.n_nodes, bool)), r"every outline node must be clamped \(free edges are not "
                                                    r"supported: outline edges are clamped\); 16 of 16 are not"),
        (dict(fixed=plate.fixed.astype(int)), r"fixed must be bool \(True where clamped\), got dtype int64"),
        (dict(opposite=plate.opposite + 100), r"opposite must be integer node indices in \[-1, 24\]"),
        (dict(region=plate.region.astype(float)), r"region must be integers"),
    ]
    for change, message in cases:
        with pytest.raises(MeshError, match=rf"mesh 'plate\(size=10,n=4,right\)': {message}"):
            check_mesh(dataclasses.replace(plate, **change))
    with pytest.raises(ParameterError, match=r"check_mesh: parameter 'mesh' must be a TriMesh \(made by "
                                             r"rhjax.patch_mesh\(...\) or rhjax.rect_wall_mesh\(...\)\), got dict"):
        check_mesh({"nodes": plate.nodes})
    assert check_mesh(plate) is plate


@pytest.mark.parametrize("n", ["x", float("nan"), 2.5, 1])
def test_square_plate_divisions_must_be_an_integer(n):
    # int(n) made 'x' and nan a raw ValueError and cut 2.5 to 2 divisions without a word
    with pytest.raises(ParameterError, match=r"parameter 'n' = .*: must be an integer in \[2, inf\)"):
        square_plate_mesh(n)


def test_square_plate_too_fine_to_solve_is_refused_before_meshing(monkeypatch):
    from rhjax import resources
    from rhjax.errors import ResourceError

    monkeypatch.setattr(resources, "available_memory", lambda: 16e9)
    with pytest.raises(ResourceError, match=r"square_plate_mesh\(h=1e-05\): a wall solve on about 2,999,994,000,003 "
                                            r"dofs .*use fewer divisions n"):
        square_plate_mesh(10**6)
    with pytest.raises(ParameterError, match=r"parameter 'pattern' = 'zz': must be one of \['crisscross', 'right', "):
        square_plate_mesh(4, pattern="zz")


def test_a_factory_returns_one_object_however_its_arguments_are_spelled():
    """Found by probing: `patch_mesh(20.0, 2.5, h=3)` and `patch_mesh(h=3)` built two mesh objects (the cache
    key was the call's spelling), so the mesh and its shell system were built twice, and a model holding a
    measured time compiled its programs again (`rhjax.errors.cached` binds the arguments first)."""
    from rhjax import cell_mesh, patch_mesh

    m = patch_mesh(h=3.0)
    assert patch_mesh(20.0, 2.5, h=3.0) is m
    assert patch_mesh(20, 2.5, 3.0, 4.0, 1.5) is m  # every default spelt out, ints for floats
    assert patch_mesh(h=3.0, grading=2.0) is not m
    assert cell_mesh(40) is cell_mesh(n_compartments=40, aspect=4.0)
    assert cell_mesh(np.int64(40)) is cell_mesh(40)
    # a float where a count belongs is refused by the factory, however often the count was built before (the
    # cache takes 40.0 for 40: with the arguments bound, every spelling would have reached the cached mesh)
    for call in (lambda: cell_mesh(n_compartments=40.0), lambda: cell_mesh(40.0)):
        with pytest.raises(ParameterError, match=r"parameter 'n_compartments' = 40.0: must be an integer"):
            call()


def test_a_factory_takes_a_0d_array_for_its_number_and_refuses_what_only_equals_one():
    """Found by probing: `patch_mesh(h=jnp.float64(3.0))` and `cell_mesh(np.array(40))` were refused as
    unhashable, and after `patch_mesh(h=3.0)` a complex `h=3+0j` (or after `aspect=1.0` a numpy `True`) was handed
    the cached mesh, which equals it, though the factory refuses it in a fresh process."""
    import jax.numpy as jnp

    from rhjax import cell_mesh, patch_mesh

    m = patch_mesh(h=3.0)
    assert patch_mesh(h=jnp.float64(3.0)) is m and patch_mesh(h=np.float32(3.0)) is m
    assert cell_mesh(np.array(40)) is cell_mesh(40) is cell_mesh(jnp.int32(40))
    with pytest.raises(ParameterError, match=r"parameter 'h' = \(3\+0j\): must be a real number"):
        patch_mesh(h=3 + 0j)
    cell_mesh(40, aspect=1.0)
    for bad in (np.True_, jnp.asarray(True)):
        with pytest.raises(ParameterError, match="parameter 'aspect'"):
            cell_mesh(40, aspect=bad)
    with pytest.raises(ParameterError, match="parameter 'n_compartments'"):
        cell_mesh(jnp.float64(40.0))  # a float where a count belongs, as 40.0 is
