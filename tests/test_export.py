"""ParaView export reads back with meshio: polygons with ROP cell data, the wall with stresses."""

import h5py
import meshio
import pytest
import numpy as np

from rhjax.export import export_paraview
from rhjax.scenes.run import run_scene

from helpers import assert_self_describing


def test_rop_result_exports_polygons_with_cell_data(tmp_path):
    res = run_scene("fig2b", {"t_max": 5.0})
    h5 = res.save(tmp_path / "b.h5", figure=False)
    assert_self_describing(h5)
    with h5py.File(h5) as f:  # relative, as steady_tol (it was labelled conc/s)
        assert f["metrics/residual"].attrs["units"] == "1/s"
    (vtu,) = export_paraview(h5)
    m = meshio.read(vtu)
    n_cells = sum(len(block.data) for block in m.cells)
    assert n_cells == len(res.groups["rop"]["Ra"])
    # each cell carries its own compartment's value (cells are grouped by polygon size, so match by vertices)
    g = res.groups["mesh"]
    off, pv = np.asarray(g["poly_offsets"]), np.asarray(g["poly_vertices"])
    compartment = {frozenset(pv[a:b].tolist()): i for i, (a, b) in enumerate(zip(off[:-1], off[1:]))}
    Ra = np.asarray(res.groups["rop"]["Ra"])
    for block, values in zip(m.cells, m.cell_data["Ra"]):
        ids = [compartment[frozenset(c.tolist())] for c in block.data]
        np.testing.assert_array_equal(values, Ra[ids])


def test_legacy_vtk_takes_every_array_without_padding(tmp_path, capfd):
    """meshio padded the 2-component arrays (centroids, principal stresses) for legacy VTK with a warning each:
    the centroids are now 3-vectors (z = 0), a pair of values two scalars."""
    with pytest.warns(UserWarning, match="no steady state"):  # a short run: a state is all the export needs
        res = run_scene("fig2b", {"t_max": 5.0, "n_compartments": 60})
    h5 = res.save(tmp_path / "b.h5", figure=False)
    capfd.readouterr()
    (vtk,) = export_paraview(h5, tmp_path / "b.vtk")
    assert "Warning" not in "".join(capfd.readouterr())
    m = meshio.read(vtk)
    centroids = np.concatenate(m.cell_data["centroids"])
    assert centroids.shape[1] == 3 and np.all(centroids[:, 2] == 0)
    np.testing.assert_allclose(np.sort(centroids[:, 0]), np.sort(res.groups["mesh"]["centroids"][:, 0]), rtol=1e-6)


def test_wall_result_exports_the_deformed_wall_with_its_stresses(tmp_path):
    res = run_scene("fig3b", {}, quick=True)
    h5 = res.save(tmp_path / "w.h5", figure=False)
    assert_self_describing(h5)
    with h5py.File(h5) as f:  # the solver that ran is in the file (it was dropped: found by probing)
        assert f.attrs["solver"] == res.notes["solver"] in ("pardiso", "superlu", "dense")
        assert f.attrs["load"].startswith("turgor_MPa=")
    (vtu,) = export_paraview(h5)
    m = meshio.read(vtu)
    with h5py.File(h5) as f:
        s = f["shell"]
        tri, pts = s["triangles"][()], s["nodes_deformed"][()]
        (block,) = m.cells
        assert block.type == "triangle"
        np.testing.assert_array_equal(block.data, tri)
        np.testing.assert_allclose(m.points, pts, rtol=0, atol=0)
        np.testing.assert_array_equal(m.point_data["displacement"], s["displacement"][()])
        for name in ("sigma", "E", "p"):  # per triangle; tensors flattened
            (values,) = m.cell_data[name]
            np.testing.assert_array_equal(values, s[name][()].reshape(len(tri), -1).squeeze())
        for name in ("sigma_principal", "S_principal"):  # a pair of values: two scalars, not a 2-vector
            for k in (0, 1):
                (values,) = m.cell_data[f"{name}_{k + 1}"]
                np.testing.assert_array_equal(values, s[name][()][:, k])
            assert name not in m.cell_data
        # the two principal directions as two 3-vectors (a 6-component array reads as a tensor in ParaView)
        for k in (0, 1):
            (values,) = m.cell_data[f"sigma_direction_{k + 1}"]
            np.testing.assert_array_equal(values, s["sigma_directions"][()][:, k, :])
    assert m.points[:, 2].max() > 0.1  # the deformed wall (µm), not the flat reference
    # a wall exports to XDMF too, and reads back the same (found by probing: the membrane's polygons cannot)
    (xdmf,) = export_paraview(h5, tmp_path / "w.xdmf")
    np.testing.assert_array_equal(meshio.read(xdmf).points, m.points)


def test_export_never_overwrites_its_input_and_refuses_polygons_in_xdmf(tmp_path):
    """Found by probing: `rhjax run ... --out r.vtu` then `rhjax export r.vtu` replaced the result with its own
    export; a membrane to `.xdmf` ended in meshio's KeyError 'polygon' after the checks."""
    from rhjax.errors import FileError, ParameterError

    h5 = _membrane_file(tmp_path / "m.h5", [0, 3, 6], [0, 1, 2, 3, 4, 5])
    disguised = tmp_path / "r.vtu"
    disguised.write_bytes(h5.read_bytes())  # an HDF5 result named like its export (no longer writable by rhjax)
    with pytest.raises(FileError, match="it is the input file"):
        export_paraview(disguised)
    assert disguised.read_bytes() == h5.read_bytes()
    with pytest.raises(ParameterError, match=r"XDMF cannot hold the membrane's polygonal compartments"):
        export_paraview(h5, tmp_path / "m.xdmf")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.h5", "r.vtu"]


def _membrane_file(path, offsets, poly_vertices, n_vertices=6):
    from rhjax.io import write_result

    return write_result(path, scene="demo", kind="rop", params={}, metrics={},
                        groups={"mesh": {"vertices": np.random.default_rng(0).random((n_vertices, 2)),
                                         "poly_offsets": np.asarray(offsets), "poly_vertices": np.asarray(poly_vertices)}})


@pytest.mark.parametrize("offsets, poly_vertices, message", [
    ([0, 3, 7], [0, 1, 2, 3, 4, 5], r"'mesh/poly_offsets' must rise from 0 to len\(poly_vertices\) = 6"),
    ([0, 2, 6], [0, 1, 2, 3, 4, 5], r"in steps of at least 3"),
    ([0, 3, 6], [0, 1, 2, 3, 4, 9], r"'mesh/poly_vertices' indexes points 0..9, but there are 6 points"),
    ([0, 3, 6], [0.0, 1, 2, 3, 4, 5], r"'mesh/poly_vertices' must be 1-D integer indices"),
    ([0.0, 3.0, 6.0], [0, 1, 2, 3, 4, 5], r"'mesh/poly_offsets' must be 1-D integer indices"),  # raw TypeError
])
def test_inconsistent_membrane_mesh_is_refused_with_the_reason(tmp_path, offsets, poly_vertices, message):
    from rhjax.errors import MeshError

    h5 = _membrane_file(tmp_path / "m.h5", offsets, poly_vertices)
    with pytest.raises(MeshError, match=message):
        export_paraview(h5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.h5"]


def test_wall_without_triangles_and_unknown_format_are_refused(tmp_path):
    from rhjax.errors import MeshError, ParameterError
    from rhjax.io import write_result

    h5 = write_result(tmp_path / "w.h5", scene="demo", kind="shell", params={}, metrics={},
                      groups={"shell": {"nodes": np.zeros((3, 2))}})
    with pytest.raises(MeshError, match="group 'shell' has no wall mesh"):
        export_paraview(h5)
    # no triangles at all: named as such, not as a corrupt file (found by probing)
    h5 = write_result(tmp_path / "w0.h5", scene="demo", kind="shell", params={}, metrics={},
                      groups={"shell": {"nodes": np.zeros((3, 2)), "triangles": np.zeros((0, 3), int)}})
    with pytest.raises(MeshError, match=r"'shell/triangles' must have shape \(T, 3\) with T > 0, found \(0, 3\)"):
        export_paraview(h5)
    with pytest.raises(ParameterError, match=r"unknown format '.png'; use one of .vtu, .xdmf, .vtk"):
        export_paraview(h5, tmp_path / "w.png")


def test_a_file_without_a_mesh_is_refused_naming_the_groups_an_export_needs(tmp_path):
    """Found by probing: the message said "holds no mesh group" and nothing of what one is. A 'mesh' group without
    polygons is none either."""
    from rhjax.errors import ParameterError
    from rhjax.io import write_result

    for name, groups in (("none.h5", {"rop": {"Ra": np.arange(3.0)}}),
                         ("centroids.h5", {"mesh": {"centroids": np.zeros((3, 2))}})):
        h5 = write_result(tmp_path / name, scene="demo", kind="rop", params={}, metrics={}, groups=groups)
        with pytest.raises(ParameterError, match=r"holds no mesh rhjax can export: it needs a group 'mesh' with "
                                                 r"'poly_offsets' \(a cell membrane, .*\) or a group 'shell' \(a wall\)"):
            export_paraview(h5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["centroids.h5", "none.h5"]


def test_good_export_is_kept_when_a_later_one_fails(tmp_path):
    from rhjax.errors import MeshError

    h5 = _membrane_file(tmp_path / "m.h5", [0, 3, 6], [0, 1, 2, 3, 4, 5])
    (vtu,) = export_paraview(h5)
    before = vtu.read_bytes()
    _membrane_file(h5, [0, 3, 6], [0, 1, 2, 3, 4, 99])
    with pytest.raises(MeshError, match="indexes points"):
        export_paraview(h5)
    assert vtu.read_bytes() == before


@pytest.mark.parametrize("content, message", [
    (b"", r"x.h5: not an HDF5 file"),
    (b"not hdf5 at all\n", r"x.h5: not an HDF5 file"),
])
def test_cli_export_of_a_bad_file_exits_2_with_a_message(tmp_path, content, message):
    import re
    import subprocess
    import sys

    (tmp_path / "x.h5").write_bytes(content)
    proc = subprocess.run([sys.executable, "-m", "rhjax.cli", "export", str(tmp_path / "x.h5")],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert re.search(r"rhjax: error: .*" + message, proc.stderr), proc.stderr


def test_sigkill_during_export_keeps_the_earlier_export_and_the_input(tmp_path):
    """`rhjax export` killed while meshio writes: the earlier VTU and the input file are untouched, and the next
    export replaces the VTU and removes the killed writer's temporary."""
    import os
    import signal
    import subprocess
    import sys
    import textwrap

    from rhjax.io import read_result

    h5 = _membrane_file(tmp_path / "m.h5", [0, 3, 6], [0, 1, 2, 3, 4, 5])
    (vtu,) = export_paraview(h5)
    before, input_before = vtu.read_bytes(), h5.read_bytes()
    script = textwrap.dedent(f"""
        import os, signal, meshio
        from rhjax.cli import main

        def write_then_die(path, *args, **kwargs):
            with open(path, "wb") as fh:
                fh.write(b"<VTKFile half written")
                fh.flush()
            os.kill(os.getpid(), signal.SIGKILL)

        meshio.write = write_then_die
        main(["export", {str(h5)!r}])
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert vtu.read_bytes() == before and h5.read_bytes() == input_before
    assert read_result(h5)["attrs"]["kind"] == "rop"
    assert len([p for p in os.listdir(tmp_path) if p.endswith(".tmp.vtu")]) == 1
    assert export_paraview(h5) == [vtu]
    assert meshio.read(vtu).points.shape == (6, 3) and sorted(os.listdir(tmp_path)) == ["m.h5", "m.vtu"]
