"""Physically dubious wall results carry a warning (issue 14): strains past the small-strain SVK range, balloons."""

import types

import numpy as np
import pytest

from rhjax import patch_mesh
from rhjax.scenes.shell import MAX_VALID_STRAIN, _max_strain, _validity


def _solution(mesh, x):
    return types.SimpleNamespace(x=x)


def _lifted(mesh, stretch=1.0, bulge=0.0):
    X = np.asarray(mesh.nodes)
    r2 = np.sum(X * X, axis=1)
    w = bulge * np.clip(1.0 - r2 / r2.max(), 0.0, None)
    return np.column_stack([stretch * X, w])


def test_uniform_stretch_strain_is_the_green_lagrange_value():
    mesh = patch_mesh(h=4.0)
    s = 1.05
    strain = _max_strain(mesh, _solution(mesh, _lifted(mesh, s)))
    assert strain == pytest.approx(0.5 * (s * s - 1.0), rel=1e-12)
    metrics, warning = _validity(mesh, _solution(mesh, _lifted(mesh, s)))
    assert metrics["valid"] == 1.0 and warning == ""


def test_large_strain_and_balloon_are_flagged_with_the_reason():
    mesh = patch_mesh(h=4.0)
    metrics, warning = _validity(mesh, _solution(mesh, _lifted(mesh, 1.3)))
    assert metrics["valid"] == 0.0 and metrics["max_strain"] > MAX_VALID_STRAIN
    assert "exceeds the small-strain range of the St Venant-Kirchhoff law (0.1)" in warning
    metrics, warning = _validity(mesh, _solution(mesh, _lifted(mesh, 1.0, bulge=15.0)))
    assert metrics["valid"] == 0.0
    assert "larger than half the wall's width (10 µm)" in warning
