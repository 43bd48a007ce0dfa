"""Scenes are data: a name, a model kind, the effects that are switched on and parameter values.

`rhjax.scenes.run.run_scene` reads a scene and builds only what its effects call for: a scene
without `auxin_transport` solves no auxin equation (auxin is the constant t/q), a ROP scene builds
no wall mesh, a shell scene without `patch_material` or `patch_pressure` builds no patch fields.

Every parameter has a spec (default, unit, allowed range) so that `--set NAME=VALUE` overrides are
checked, with a message naming the parameter and its range, before anything is traced.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

from ..errors import ParameterError
from ..spec import GRADING_RANGE, MAX_EDGE_SHARE, ParamSpec, specs


_POS = dict(lo=0.0, lo_open=True)
_NONNEG = dict(lo=0.0)

#: `rhjax.rop.solve.SOLVERS`, spelled out so that the registry (and `rhjax --help`) does not import the ROP
#: solvers; tests/test_scenes.py holds the two equal.
ROP_SOLVERS = ("rk4", "etdrk4", "rodas4", "rk4-diffrax", "tsit5", "dopri5", "kvaerno5")

#: Settings of a ROP scene that are not model parameters: mesh, auxin solve, integrator, tolerances. The model
#: parameters (paper Table 1) are the fields of `AuxinParams` and `RopParams` (`kind_specs`).
ROP_SETTINGS: dict[str, ParamSpec] = {
    "n_compartments": ParamSpec(286, "1", "number of polygonal compartments on the outer membrane; it sets the "
                                "depth of the one-row auxin source and sink too, so results at fixed rates change with "
                                "it (rhjax.mesh.cell)", lo=20, hi=20000),
    "aspect": ParamSpec(4.0, "1", "cell length / width", lo=1.0, hi=20.0),
    "mesh_seed": ParamSpec(0, "1", "seed of the centroidal Voronoi mesh", lo=0, hi=2**31 - 1),
    "auxin_method": ParamSpec("direct", "", "auxin equilibrium by one linear solve or by time stepping",
                              choices=("direct", "time")),
    # rodas4 lands on the equilibrium of RK4 at half its default step on every Fig 2 scene (≤ 1e-8,
    # tests/test_rop_fast.py) at a tenth of RK4's time (benchmarks/README.md); "rk4" is the paper's method.
    "solver": ParamSpec("rodas4", "", "ROP integrator (rodas4: L-stable Rosenbrock, no step limit; rk4: the "
                        "paper's explicit method)", choices=ROP_SOLVERS),
    "dt": ParamSpec(0.0, "s", "RK4 step (0 = automatic, a safe fraction of the stability limit)", **_NONNEG),
    "rtol": ParamSpec(0.0, "1", "relative tolerance of adaptive solvers (0 = the solver's default: 1e-3 for "
                      "rodas4, 1e-4 for rodas4 without the polish, 1e-6 otherwise)", lo=0.0, hi=1e-1),
    "steady_tol": ParamSpec(1e-8, "1/s", "steady state when max|dy/dt| / max|y| falls below this", lo=1e-14, hi=1e-2),
    "t_max": ParamSpec(2.0e5, "s", "give up (and say so) if no steady state by this time", **_POS),
    "max_steps": ParamSpec(0, "1", "give up (and say so) after this many integrator steps (0 = the solver's "
                           "default, rhjax.solve_rop's max_steps)", lo=0, hi=10**9),
    "polish_tol": ParamSpec(-1.0, "1/s", "hand over to a Newton polish once the relative residual is below this "
                            "(accepted only if Newton converges to a linearly stable state nearby; 0 = off: integrate "
                            "to steady_tol; negative = the solver's default, rhjax.rop.POLISH_TOL: 1e-6 for rodas4, "
                            "1e-5 for rk4 and etdrk4)", lo=-1.0, hi=1e-2),
    "init_seed": ParamSpec(0, "1", "seed of the small random perturbation of the initial state", lo=0, hi=2**31 - 1),
}

@dataclasses.dataclass(frozen=True)
class Scene:
    """A named simulation: model kind, switched-on effects and parameter values.

    **Main arguments:**

    - `name`: the scene's name on the command line.
    - `kind`: `"rop"`, `"shell"` or `"coupled"`.
    - `summary`: one line for `rhjax scenes`.
    - `effects`: the effects this scene simulates (e.g. `{"auxin_transport", "rop"}`).
    - `values`: parameter values that differ from the kind's defaults.

    **Other arguments:**

    - `quick`: values used instead with `--quick` (smaller meshes, looser tolerances).
    - `paper`: the paper's statement this scene reproduces (for the report).
    """

    name: str
    kind: str
    summary: str
    effects: frozenset[str]
    values: Mapping[str, object] = dataclasses.field(default_factory=dict)
    quick: Mapping[str, object] = dataclasses.field(default_factory=dict)
    paper: str = ""

    def specs(self) -> dict[str, ParamSpec]:
        """`{name: ParamSpec}` of every parameter of this scene's kind (`kind_specs`)."""
        return kind_specs(self.kind)

    def resolve(self, overrides: Mapping[str, object] | None = None, *, quick: bool = False) -> dict:
        """All parameters of this scene: defaults, then scene values, quick values, overrides.

        Unknown names raise `ParameterError` listing the valid ones; values are range-checked; an override of a
        parameter that only an effect this scene lacks would read (`effect_params`) is refused.
        """
        specs = self.specs()
        params = {k: s.default for k, s in specs.items()}
        for layer in [self.values] + ([self.quick] if quick else []) + [overrides or {}]:
            own = dict(params)  # after the last layer: the scene's values, what an unused parameter must keep
            for k, v in layer.items():
                if k not in specs:
                    raise ParameterError(
                        f"unknown parameter '{k}' for scene '{self.name}'; valid names: {', '.join(sorted(specs))}"
                    )
                params[k] = v
        dependent = DEPENDENT_SPECS.get(self.kind, {})
        checked = {k: specs[k].check(k, v) for k, v in params.items() if k not in dependent}
        for k, spec_of in dependent.items():  # by the one spec their range has, given the others' values
            checked[k] = spec_of(checked).check(k, params[k])
        params = {k: checked[k] for k in params}  # in the specs' order
        self._check_unused(params, own)
        return params

    def _check_unused(self, params: Mapping[str, object], own: Mapping[str, object]) -> None:
        """A parameter that only an effect this scene lacks reads (`effect_params`) must keep the scene's value:
        another value would not be run, yet the result file would record it as run."""
        specs = self.specs()
        for effect, names in effect_params(self.kind).items():
            if effect in self.effects:
                continue
            for k in names:
                own[k] = specs[k].check(k, own[k])  # as the run's value is: 0 and 0.0 are one value
                if params[k] != own[k]:
                    with_effect = [n for n, s in SCENES.items() if s.kind == self.kind and effect in s.effects]
                    raise ParameterError(
                        f"parameter '{k}' = {_show(params[k])}: scene '{self.name}' has no {effect} effect "
                        f"({EFFECT_MEANING[effect]}), so it must be {_show(own[k])}; scenes with it: "
                        f"{', '.join(with_effect)}")

    @property
    def panel(self) -> str:
        """The paper's panel this scene reproduces ("Fig 3C"), read from `paper`; "" for a scene beyond the paper."""
        head = self.paper.split(":", 1)[0]
        return head if head.startswith("Fig ") and ":" in self.paper else ""

    def title(self, params: Mapping[str, object] | None = None, metrics: Mapping[str, float] | None = None) -> str:
        """A figure's title. Without `params`: `"NAME: summary"`, the paper's expectation at the scene's values.
        With `params` (a run's resolved parameters) it says what ran ("Fig 3C (fig3c): softened patch (50 MPa)"),
        with `metrics` also what it measured ("-> circumferential stress around it (alignment -0.150, ...)"), both
        from the run (`rhjax.scenes.titles`), never from the paper's expectation; a last line names the values
        the run set otherwise than the scene (its own and its quick ones)."""
        if not params:
            return f"{self.name}: {self.summary}"
        from .titles import describe

        what, outcome = describe(self, params, metrics)
        lines = [f"{self.panel} ({self.name}): {what}" if self.panel else f"{self.name}: {what}"]
        if outcome:
            lines.append(f"-> {outcome}")
        plain, quick = self.resolve(), self.resolve(quick=True)
        changed = [f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}"
                   for k, v in params.items() if k in plain and v != plain[k] and v != quick[k]]
        if changed:
            lines.append("run with " + ", ".join(changed))
        return "\n".join(lines)

    def parse_overrides(self, assignments: list[str]) -> dict:
        """Parse `NAME=VALUE` strings (from `--set`) into typed, range-checked overrides; a parameter whose range
        depends on others (`DEPENDENT_SPECS`) is read after them, with the one spec their values give it."""
        specs, dependent = self.specs(), DEPENDENT_SPECS.get(self.kind, {})
        out, later = {}, {}
        for item in assignments:
            if "=" not in item:
                raise ParameterError(f"--set expects NAME=VALUE, got {item!r}")
            name, text = item.split("=", 1)
            name = name.strip()
            if name not in specs:
                raise ParameterError(
                    f"unknown parameter '{name}' for scene '{self.name}'; valid names: {', '.join(sorted(specs))}"
                )
            if name in dependent:
                later[name] = text
            else:
                out[name] = specs[name].parse(name, text)
        if later:
            others = {**self.resolve(), **out}
            out.update({name: dependent[name](others).parse(name, text) for name, text in later.items()})
        return out


#: Settings of a shell scene that are not `WallParams` fields: geometry, mesh, load convention, solver, sweep.
#: `radius` is the patch radius the mesh is built with (the `WallParams.radius` of a built wall is fixed by it).
SHELL_SETTINGS: dict[str, ParamSpec] = {
    "geometry": ParamSpec("patch", "", "square 20x20 µm wall with a central patch, or the elongated cell wall",
                          choices=("patch", "rect")),
    "size": ParamSpec(20.0, "µm", "side of the square wall", lo=1.0, hi=1000.0),
    "length": ParamSpec(80.0, "µm", "length of the rectangular wall (geometry=rect)", lo=1.0, hi=1000.0),
    "width": ParamSpec(20.0, "µm", "width of the rectangular wall (geometry=rect)", lo=1.0, hi=1000.0),
    "radius": ParamSpec(2.5, "µm", "patch radius R (not given in the paper)", lo=0.05, hi=500.0),
    "h": ParamSpec(1.0, "µm", "far-field mesh edge length (edges near the patch and clamp are h/grading)",
                   lo=0.05, hi=10.0),
    "grading": ParamSpec(4.0, "1", "far-field / near-feature edge length ratio", lo=GRADING_RANGE[0],
                         hi=GRADING_RANGE[1]),
    "ratio_of": ParamSpec("turgor", "", "P_ratio multiplies the turgor (paper) or the applied load",
                          choices=("turgor", "load")),
    "atm_offset": ParamSpec(True, "", "applied load = turgor - 1 atm (paper §2.3)"),
    "newton_rtol": ParamSpec(1e-9, "1", "Newton tolerance on the residual relative to the load", lo=1e-14, hi=1e-2),
    # `rhjax.linalg.sparse.SOLVERS` but "banded" (LAPACK's band LU: narrow-band systems, not a wall's tangent),
    # plus "auto", spelled out so that the registry does not import it
    "wall_solver": ParamSpec("auto", "", "direct solver of the shell Newton: auto (PARDISO, else SuperLU: host, "
                             "sparse), pardiso, superlu, or dense (an LU in the compiled program: small walls, a "
                             "GPU; its programs are kept by the persistent compile cache)",
                             choices=("auto", "pardiso", "superlu", "dense")),
    "sweep_points": ParamSpec(7, "1", "pressure ratios in the fig4d sweep", lo=2, hi=200),
    "sweep_max": ParamSpec(2.5, "1", "largest pressure ratio of the fig4d sweep (past the paper's 2, to show "
                                     "where a softened patch turns radial)", lo=1.0, hi=20.0),
}

def wall_h_spec(side: float) -> ParamSpec:
    """The spec of a wall's mesh edge `h` on a wall whose smallest side is `side` (µm): `SHELL_SETTINGS["h"]`
    capped at `MAX_EDGE_SHARE * side`, so that `h` has one range in every message (found by probing: `h = 0` was
    refused with [0.05, 10], `h = 7` on the 20 µm wall by the mesh with (0, 5])."""
    spec = SHELL_SETTINGS["h"]
    return dataclasses.replace(spec, hi=min(spec.hi, MAX_EDGE_SHARE * side))


def _wall_side(p) -> float:
    return p["size"] if p["geometry"] == "patch" else min(p["length"], p["width"])


#: Parameters whose range depends on other parameters' values: `{kind: {name: spec of it given the others'
#: checked values}}`, used by `Scene.resolve` instead of the name's plain spec (before the cost estimate).
DEPENDENT_SPECS = {"shell": {"h": lambda p: wall_h_spec(_wall_side(p))}}

_CONSTANT_AUXIN = dict(D_a=0.0, s_in=0.0, s_out=0.0, q=0.1)

SCENES: dict[str, Scene] = {}


def register(scene: Scene) -> Scene:
    """Add a scene to the registry (names must be unique)."""
    if scene.name in SCENES:
        raise ValueError(f"scene {scene.name!r} registered twice")
    SCENES[scene.name] = scene
    return scene


def get_scene(name: str) -> Scene:
    """Look up a scene by name; unknown names raise `ParameterError` listing the known ones."""
    try:
        return SCENES[name]
    except KeyError:
        raise ParameterError(f"unknown scene '{name}'; known scenes: {', '.join(SCENES)}") from None


register(Scene(
    "fig2a", "rop", "auxin gradient (basal source, apical sink) -> one basal, central ROP patch",
    frozenset({"auxin_transport", "rop"}),
    paper="Fig 2A: with a ~20% auxin gradient, active ROP forms one patch, central and near the basal end.",
))
register(Scene(
    "fig2b", "rop", "constant auxin 1.1 -> low ROP activation, no clear peak (paper)",
    frozenset({"rop"}), dict(_CONSTANT_AUXIN, t=0.11),
    paper="Fig 2B: constant auxin 1.1 gives low ROP activation with no clear peaks.",
))
register(Scene(
    "fig2c", "rop", "constant auxin 1.2 -> one peak near the middle of the cell axis",
    frozenset({"rop"}), dict(_CONSTANT_AUXIN, t=0.12),
    paper="Fig 2C: constant auxin 1.2 gives one peak, closer to the middle of the apical-basal axis.",
))
register(Scene(
    "fig2d", "rop", "constant auxin 1.3 -> several ROP peaks throughout the cell",
    frozenset({"rop"}), dict(_CONSTANT_AUXIN, t=0.13),
    paper="Fig 2D: constant auxin 1.3 gives several peaks throughout the cell.",
))

_SHELL_QUICK = dict(h=2.0, grading=4.0)
_SOFT, _STIFF, _PRESS = dict(E_ratio=0.7), dict(E_ratio=1.3), dict(P_ratio=2.0)
_MAT, _PRS = frozenset({"shell", "patch_material"}), frozenset({"shell", "patch_pressure"})

register(Scene(
    "uniform", "shell", "uniform 20x20x0.5 µm wall under turgor: the reference stress pattern",
    frozenset({"shell"}), quick=_SHELL_QUICK,
    paper="A clamped square under uniform turgor: the reference for every patch scene.",
))
register(Scene(
    "fig3a", "shell", "elongated rectangular cell wall: first principal stress across the long axis",
    frozenset({"shell"}), dict(geometry="rect"), quick=dict(h=4.0, grading=2.0),
    paper="Fig 3A: the first principal stress is mostly perpendicular to the long axis of the cell.",
))
register(Scene(
    "fig3b", "shell", "softened patch (70 MPa): circumferential stress around it",
    _MAT, _SOFT, quick=_SHELL_QUICK,
    paper="Fig 3B: local loosening gives circumferential maximal principal stress around the patch.",
))
register(Scene(
    "fig3c", "shell", "stiffened patch (130 MPa): radial stress around it",
    _MAT, _STIFF, quick=_SHELL_QUICK,
    paper="Fig 3C: local stiffening gives a radial pattern of maximal stress around the patch.",
))
register(Scene(
    "fig3d", "shell", "deflection profiles across the patch: soft (E_ratio) bulges, stiff (2 - E_ratio) flattens",
    _MAT | {"deflection_profiles"}, _SOFT, quick=_SHELL_QUICK,
    paper="Fig 3D: a softened patch bulges out, a stiffened patch flattens, relative to the uniform wall.",
))
register(Scene(
    "fig3e", "shell", "stiffened patch, close-up: stress magnitude and directions near the patch",
    _MAT | {"close_up"}, _STIFF, quick=_SHELL_QUICK,
    paper="Fig 3E: close to a stiffened patch the maximal stress is radial.",
))
register(Scene(
    "fig4a", "shell", "extra pressure in the patch (0.4 vs 0.2 MPa): radial stress",
    _PRS, _PRESS, quick=_SHELL_QUICK,
    paper="Fig 4A: increased outward force in the patch gives radial stress around it.",
))
register(Scene(
    "fig4b", "shell", "softened patch with extra pressure: radial above a threshold",
    _MAT | _PRS, dict(_SOFT, **_PRESS), quick=_SHELL_QUICK,
    paper="Fig 4B: increased pressure can give a radial pattern even with a softened patch (above a threshold).",
))
register(Scene(
    "fig4c", "shell", "stiffened patch with extra pressure: more strongly radial",
    _MAT | _PRS, dict(_STIFF, **_PRESS), quick=_SHELL_QUICK,
    paper="Fig 4C: stiffening plus increased pressure gives a slightly stronger radial pattern.",
))
register(Scene(
    "fig4d", "shell", "alignment vs patch pressure ratio 1..sweep_max (2.5), uniform and softened patch",
    _MAT | _PRS | {"pressure_sweep"}, _SOFT, quick=dict(_SHELL_QUICK, sweep_points=4),
    paper="Fig 4D: a large pressure difference is needed to turn the pattern radial.",
))

#: Settings of a coupled scene (rhjax.coupled): cell 12.8 × 3.2 length units ↦ wall 80 × 20 µm (1 length unit =
#: 6.25 µm); the model parameters are the fields of `CoupledParams`, the fixed auxin/ROP ones those of fig2a.
COUPLED_SETTINGS: dict[str, ParamSpec] = {
    "n_compartments": ParamSpec(286, "1", "compartments of the cell mesh (ROP model)", lo=20, hi=20000),
    "mesh_seed": ParamSpec(0, "1", "seed of the cell mesh", lo=0, hi=2**31 - 1),
    "h": ParamSpec(3.0, "µm", "far-field edge length of the 80 x 20 µm wall mesh", lo=0.2, hi=5.0),
    "grading": ParamSpec(1.5, "1", "far-field / outline edge length ratio", lo=GRADING_RANGE[0], hi=GRADING_RANGE[1]),
}



def _model_specs(kind: str) -> dict[str, ParamSpec]:
    """The specs of the model parameters of `kind`, read from its parameter classes (imported for this kind
    only: a ROP scene never imports the shell)."""
    if kind == "rop":
        from ..rop.auxin import AuxinParams
        from ..rop.model import RopParams

        return {**specs(AuxinParams), **specs(RopParams)}
    if kind == "shell":
        from ..wall import WallParams

        return specs(WallParams)
    from ..coupled import CoupledParams

    return specs(CoupledParams)


def kind_specs(kind: str) -> dict[str, ParamSpec]:
    """`{name: ParamSpec}` of every parameter of a scene of `kind`: the model's parameters (from the
    parameter classes), then the kind's settings."""
    settings = {"rop": ROP_SETTINGS, "shell": SHELL_SETTINGS, "coupled": COUPLED_SETTINGS}
    if kind not in settings:
        raise ParameterError(f"unknown scene kind '{kind}'; known kinds: {', '.join(settings)}")
    return {**_model_specs(kind), **settings[kind]}


#: What a scene lacking each effect does instead (for the messages of `effect_params`).
EFFECT_MEANING = {
    "auxin_transport": "auxin is the constant t/q",
    "patch_material": "the wall has one modulus",
    "patch_pressure": "the wall has one pressure",
}

#: The parameters of a constant-auxin ROP scene's auxin: `A = t/q` (rhjax.scenes.rop.rop_fields).
CONSTANT_AUXIN = ("t", "q")


def effect_params(kind: str) -> dict[str, tuple[str, ...]]:
    """`{effect: parameters}` of a scene of `kind`: the parameters only that effect reads, which a scene without it
    refuses at another value than its own (`Scene.resolve`). For the ROP, every field of Eq 1 (`AuxinParams`)
    but `CONSTANT_AUXIN`, and the auxin solve's method; for the wall, the patch's two ratios. The chain
    (`coupled`) has every effect."""
    if kind == "rop":
        from ..rop.auxin import AuxinParams

        return {"auxin_transport": tuple(k for k in specs(AuxinParams) if k not in CONSTANT_AUXIN)
                + ("auxin_method",)}
    if kind == "shell":
        return {"patch_material": ("E_ratio",), "patch_pressure": ("P_ratio",)}
    return {}


def _show(value) -> str:
    return f"{value:g}" if isinstance(value, float) else repr(value)


_COUPLED = frozenset({"auxin_transport", "rop", "shell", "coupling"})
_COUPLED_QUICK = dict(h=4.0, grading=2.0)

register(Scene(
    "coupled-soft", "coupled", "auxin -> ROP patch -> softened wall where ROP is active: circumferential stress",
    _COUPLED, dict(E_ratio=0.7), quick=_COUPLED_QUICK,
    paper="Beyond the paper (its 'main challenge'): ROP-driven loosening gives the fig3b pattern at the ROP patch.",
))
register(Scene(
    "coupled-stiff", "coupled", "auxin -> ROP patch -> stiffened wall where ROP is active: radial stress",
    _COUPLED, dict(E_ratio=1.3), quick=_COUPLED_QUICK,
    paper="Beyond the paper: ROP-driven stiffening gives the fig3c pattern at the ROP patch.",
))
register(Scene(
    "coupled-pressure", "coupled", "auxin -> ROP patch -> extra outward force where ROP is active: radial stress",
    _COUPLED, dict(P_ratio=2.0), quick=_COUPLED_QUICK,
    paper="Beyond the paper: ROP-driven extra pressure gives the fig4a pattern at the ROP patch.",
))
