import numpy as np
import pytest

from rhjax.mesh.cell import DEFAULT_WIDTH, cell_mesh
from rhjax.errors import MeshError, ParameterError


@pytest.fixture(scope="module")
def mesh():
    return cell_mesh()


def test_default_layout(mesh):
    assert mesh.n == 286
    assert mesh.width == DEFAULT_WIDTH and mesh.length == pytest.approx(4.0 * DEFAULT_WIDTH)
    assert mesh.poly_offsets.shape == (mesh.n + 1,) and mesh.poly_offsets[-1] == mesh.poly_vertices.size
    assert np.all(mesh.edges[:, 0] < mesh.edges[:, 1])
    assert len({tuple(e) for e in mesh.edges}) == len(mesh.edges)


def test_tiles_rectangle_ccw(mesh):
    assert mesh.area.sum() == pytest.approx(mesh.length * mesh.width, rel=1e-12)
    for i in range(mesh.n):
        p = mesh.polygon(i)
        x, y = p[:, 0], p[:, 1]
        signed = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
        assert signed == pytest.approx(mesh.area[i], rel=1e-12)  # positive: counter-clockwise
    assert mesh.vertices[:, 0].min() == 0.0 and mesh.vertices[:, 0].max() == mesh.length
    assert mesh.vertices[:, 1].min() == 0.0 and mesh.vertices[:, 1].max() == mesh.width
    assert mesh.boundary_length.sum() == pytest.approx(2 * (mesh.length + mesh.width), rel=1e-10)


def test_quality_cvt(mesh):
    # A converged CVT is near-uniform: areas within a factor ~2, mostly hexagons.
    assert mesh.area.max() / mesh.area.min() < 2.5
    sides = np.diff(mesh.poly_offsets)
    assert np.mean(sides[~mesh.boundary] == 6) > 0.5
    # wall length / centroid distance stays O(1) on average
    assert 0.3 < np.median(mesh.edge_length / mesh.edge_distance) < 1.5


def test_source_sink_rows(mesh):
    assert mesh.source.any() and mesh.sink.any() and not np.any(mesh.source & mesh.sink)
    h = np.sqrt(mesh.area.mean())
    assert mesh.centroids[mesh.source, 0].max() < 1.5 * h
    assert mesh.centroids[mesh.sink, 0].min() > mesh.length - 1.5 * h
    assert np.all(mesh.boundary[mesh.source]) and np.all(mesh.boundary[mesh.sink])
    two = cell_mesh(source_rows=2)
    assert two.source.sum() > 1.7 * mesh.source.sum()


def test_deterministic():
    # built twice (the uncached factory: the cached one returns the same object)
    build = cell_mesh.__wrapped__
    a, b = build(n_compartments=60, seed=3), build(n_compartments=60, seed=3)
    assert a is not b
    for field in ("vertices", "centroids", "area"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert cell_mesh(n_compartments=60, seed=3) is cell_mesh(n_compartments=60, seed=3)  # and the cache keeps one
    c = cell_mesh(n_compartments=60, seed=4)
    assert not np.allclose(a.centroids, c.centroids)


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(n_compartments=3), "n_compartments"),
        (dict(aspect=0.0), "aspect"),
        (dict(aspect=-1.0), "aspect"),
        (dict(width=float("nan")), "width"),
        (dict(source_rows=0), "source_rows"),
        (dict(n_compartments=2.5), "n_compartments"),
    ],
)
def test_bad_arguments(kw, msg):
    with pytest.raises(ParameterError, match=msg):
        cell_mesh(**kw)


def test_too_thin():
    with pytest.raises(MeshError, match="aspect"):
        cell_mesh(n_compartments=40, aspect=100.0)


def test_relaxation_is_kept_on_disk_and_gives_the_same_mesh(tmp_path, monkeypatch):
    """The Lloyd relaxation is written to rhjax's cache folder and read back by the next build (proved by a
    planted file changing the mesh); a corrupt or implausible file is recomputed; `RHJAX_NO_CACHE=1` writes
    nothing. The mesh from the cache is bit-identical to the one computed."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv("RHJAX_NO_CACHE", raising=False)
    build = cell_mesh.__wrapped__  # the in-process cache would answer before the disk is asked
    kw = dict(n_compartments=40, lloyd_iterations=30, seed=7)
    computed = build(**kw)
    (file,) = (tmp_path / "rhjax" / "cell_mesh").glob("lloyd-*.npy")
    loaded = build(**kw)
    for field in ("vertices", "poly_vertices", "centroids", "area", "edges", "edge_length", "source", "sink"):
        assert np.array_equal(getattr(computed, field), getattr(loaded, field)), field

    relaxed = np.load(file)
    np.save(file, relaxed[::-1].copy())  # the same generators in another order: a plausible, different answer
    assert not np.array_equal(build(**kw).centroids, computed.centroids)

    for bad in (b"not an npy file", b"", None):  # b"": an empty file ended every ROP run in np.load's EOFError
        if bad is None:
            np.save(file, relaxed[:10])  # wrong shape
        else:
            file.write_bytes(bad)
        again = build(**kw)
        assert np.array_equal(again.centroids, computed.centroids)
        assert np.array_equal(np.load(file), relaxed)  # rewritten

    for off in ("1", "true", "YES", "on"):  # only "1" turned it off; "true" kept the cache without a word
        other = tmp_path / f"off-{off}"
        monkeypatch.setenv("XDG_CACHE_HOME", str(other))
        monkeypatch.setenv("RHJAX_NO_CACHE", off)
        assert np.array_equal(build(**kw).centroids, computed.centroids)
        assert not other.exists()
    monkeypatch.setenv("RHJAX_NO_CACHE", "0")
    build(**kw)
    assert (tmp_path / "off-on" / "rhjax" / "cell_mesh").exists()
