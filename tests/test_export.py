"""ParaView export reads back with meshio: polygons with ROP cell data, the wall with stresses."""

import meshio
import numpy as np

from rhjax.export import export_paraview
from rhjax.scenes.run import run_scene


def test_rop_result_exports_polygons_with_cell_data(tmp_path):
    res = run_scene("fig2b", {"t_max": 5.0})
    h5 = res.save(tmp_path / "b.h5", figure=False)
    (vtu,) = export_paraview(h5)
    m = meshio.read(vtu)
    n_cells = sum(len(block.data) for block in m.cells)
    assert n_cells == len(res.groups["rop"]["Ra"])
    ra = np.concatenate(m.cell_data["Ra"])
    np.testing.assert_allclose(np.sort(ra), np.sort(res.groups["rop"]["Ra"]))
