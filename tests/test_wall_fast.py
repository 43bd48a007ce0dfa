"""The wall equilibrium compiles once per mesh (issue 12): all wall scenes on one mesh share one forward
program, and the per-element field gradients come from the same adjoint as the parameter gradient."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import count_compiles

from rhjax.scenes.registry import SCENES
from rhjax.scenes.run import run_scene
from rhjax.wall import alignment_field_gradients, wall_model

H = 4.0  # the coarse mesh of tests/test_implicit_shell.py (shares its compiled model in one session)


def test_wall_scenes_on_one_mesh_share_one_forward_program():
    """Every patch-geometry wall scene (uniform and patch material, conservative and follower load, the sweep,
    the profiles) on one mesh: the shell Newton is compiled once, whatever the values and the load path."""
    names = [n for n, s in SCENES.items() if s.kind == "shell" and s.values.get("geometry", "patch") == "patch"]
    assert len(names) == 9
    metrics = {}
    with count_compiles() as compiles:
        for name in names:
            metrics[name] = run_scene(name, {"h": H, "grading": 2.0, **({"sweep_points": 3} if name == "fig4d" else {})}).metrics
    newton = [c for c in compiles if "equilibrium" in c]
    assert newton == ["jit(equilibrium)"], compiles
    # the load paths really differ (uniform: conservative; fig4a: follower) and both converged
    assert metrics["uniform"]["load_steps"] == 1 and metrics["fig4a"]["load_steps"] == 1
    assert metrics["fig3b"]["radial_alignment"] < metrics["uniform"]["radial_alignment"] < metrics["fig3c"]["radial_alignment"]


@pytest.fixture(scope="module")
def model():
    return wall_model(h=H)


def test_field_gradients_match_central_differences(model):
    """∂a/∂E_e and ∂a/∂p_e (one adjoint) against central differences of the same compiled program, on
    elements inside the patch, in the alignment annulus and far out."""
    theta = model.params(E_ratio=0.7, P_ratio=2.0)
    a, fg, u, info = alignment_field_gradients(model, theta)
    assert bool(info.converged) and fg.E.shape == fg.p.shape == (model.system.n_triangles,)
    # the same value and parameter gradient as alignment_and_grad (one program, zero increments)
    a2, g, _, _ = model.alignment_and_grad(theta)
    assert a == a2
    # chain rule: ∂a/∂E (uniform background modulus) = Σ_e ∂a/∂E_e ∂E_e/∂E
    chi = np.asarray(model.chi)
    dE_dE = 1.0 + (float(theta.E_ratio) - 1.0) * chi
    assert float(jnp.sum(fg.E * dE_dE)) == pytest.approx(float(g.E), rel=1e-9)
    c = np.asarray(model.system.centroids()) - np.asarray(model.center)
    r = np.hypot(c[:, 0], c[:, 1]) / model.R0
    picks = [int(np.argmin(np.abs(r - x))) for x in (0.3, 1.2, 3.0)]
    T = model.system.n_triangles
    for name, grad, eps in (("E", fg.E, 1e-3), ("p", fg.p, 1e-6)):
        for e in picks:
            d = np.zeros(T)
            d[e] = eps
            fields = lambda s: (s * d, np.zeros(T)) if name == "E" else (np.zeros(T), s * d)  # noqa: E731
            fp = alignment_field_gradients(model, theta, u, fields(1.0))[0]
            fm = alignment_field_gradients(model, theta, u, fields(-1.0))[0]
            fd = (fp - fm) / (2 * eps)
            print(f"{name}_{e} (r/R {r[e]:.2f}): adjoint {float(grad[e]): .10e} fd {fd: .10e}")
            assert float(grad[e]) == pytest.approx(fd, rel=1e-6, abs=1e-6 * float(jnp.max(jnp.abs(grad))))
