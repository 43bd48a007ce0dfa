"""Pattern read-outs on a compartment mesh: ROP peaks and the scene metrics."""

from __future__ import annotations

import numpy as np

from ..mesh.cell import CellMesh
from ..errors import ParameterError, check_real


def peak_prominences(mesh: CellMesh, field) -> tuple[np.ndarray, np.ndarray]:
    """Local maxima of `field` over the compartment graph and their topographic prominences.

    A compartment is a local maximum when it exceeds all its neighbours. Its prominence is its
    height above the highest "saddle" through which it connects to a higher maximum (for the global
    maximum: above the field minimum), computed by a union–find sweep from the top down (0-dim
    persistence). **Returns:** `(indices, prominences)`, highest maximum first.
    """
    u = finite_field("field", field, mesh.n)  # an all-NaN field gave 7 "peaks" of NaN prominence
    adj = [[] for _ in range(mesh.n)]
    for i, j in mesh.edges:
        adj[i].append(j)
        adj[j].append(i)
    parent = np.full(mesh.n, -1)
    peak_of = {}  # root -> index of the highest compartment of that component
    prom = {}

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in np.argsort(-u, kind="stable"):
        parent[i] = i
        peak_of[i] = i
        for j in adj[i]:
            if parent[j] < 0:
                continue
            ri, rj = find(i), find(j)
            if ri == rj:
                continue
            # Merging at height u[i]: the lower of the two peaks dies here.
            lo, hi = sorted((ri, rj), key=lambda r: u[peak_of[r]])
            if peak_of[lo] != i:
                prom[peak_of[lo]] = u[peak_of[lo]] - u[i]
            parent[lo] = hi
    top = peak_of[find(int(np.argmax(u)))]
    prom[top] = u[top] - u.min()
    idx = np.array(sorted(prom, key=lambda k: -u[k]), dtype=np.int64)
    return idx, np.array([prom[k] for k in idx])


def finite_field(name: str, field, n: int | None = None, *, allow_scalar: bool = False) -> np.ndarray:
    """`field` as a float array (of shape `(n,)` when `n` is given; or a scalar with `allow_scalar`), or
    `ParameterError` if it is not an array of reals of that shape or holds NaN or Inf: no read-out of a failed
    solve (an empty, text or wrongly shaped field raised numpy's own errors; found by probing)."""
    try:
        u = np.asarray(field, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"field '{name}': cannot read {type(field).__name__} as an array of reals") from None
    if n is not None and u.shape != (n,) and not (allow_scalar and u.ndim == 0):
        raise ParameterError(f"field '{name}' has shape {u.shape}: must have shape ({n},), one value per compartment")
    bad = ~np.isfinite(u)
    if bad.any():
        raise ParameterError(f"field '{name}' holds {int(bad.sum())} NaN/Inf values (first at compartment "
                             f"{int(np.flatnonzero(bad.ravel())[0])}): no read-out of a failed solve")
    return u


def find_peaks(mesh: CellMesh, Ra, prominence: float = 0.1, flat_tol: float = 0.5) -> np.ndarray:
    """Indices of distinct peaks of `Ra`, highest first.

    A peak is a local maximum over the compartment graph whose topographic prominence
    (`peak_prominences`) is at least `prominence × (max Ra − min Ra)`. A field needs a contrast to have
    peaks at all: when its relative range `(max Ra − min Ra) / max|Ra|` is below `flat_tol` (default 0.5:
    the highest compartment less than twice the lowest) it has none ("low activation throughout", paper
    Fig 2B): a 17–36 % modulation is not a patch. The paper's patches have max/min ≈ 330–390.
    A field with NaN or Inf is refused (`ParameterError`).
    """
    prominence = check_real("prominence", prominence, 0.0, 1.0, lo_open=True)
    flat_tol = check_real("flat_tol", flat_tol, 0.0, 1.0)
    u = finite_field("Ra", Ra, mesh.n)
    span = u.max() - u.min()
    if span <= flat_tol * np.abs(u).max():
        return np.zeros(0, dtype=np.int64)
    idx, prom = peak_prominences(mesh, u)
    return idx[prom >= prominence * span]


def rop_balance_error(mesh: CellMesh, Ra, *, b, r, p, a=0.0, e=0.0, Ri=None) -> float:
    """Relative error of the total-ROP balance `Σ (a + b)_i A_i = Σ ((r + p·boundary)_i Ra_i + e_i Ri_i) A_i`
    (`A_i` the compartment areas).

    Summing Eqs 2–3 with area weights cancels diffusion and activation, so at equilibrium production (`a`,
    `b`) balances degradation (`r`, plus `p` on the outline, and `e` of the inactive form). Each rate is a
    number or a per-compartment field `(n,)`; `Ri` is needed only when `e` is not 0.
    """
    n = mesh.n
    rate = {k: finite_field(k, v, n, allow_scalar=True) for k, v in dict(a=a, b=b, r=r, p=p, e=e).items()}
    Ra = finite_field("Ra", Ra, n)
    area = mesh.area
    inactive_loss = 0.0
    if np.any(rate["e"] != 0):
        if Ri is None:
            raise ParameterError("rop_balance_error: e ≠ 0 degrades the inactive form; pass its field Ri")
        inactive_loss = rate["e"] * finite_field("Ri", Ri, n)
    prod = float(np.sum((rate["a"] + rate["b"]) * area))
    loss = float(np.sum(((rate["r"] + rate["p"] * mesh.boundary) * Ra + inactive_loss) * area))
    if prod == 0:
        raise ParameterError("rop_balance_error: a = b = 0, no ROP is made: there is no balance to compare with")
    return float(abs(prod - loss) / abs(prod))


def rop_metrics(mesh: CellMesh, Ra, Ri, auxin, sol=None, params=None, *, prominence: float = 0.1) -> dict:
    """Scene metrics of an active-ROP pattern.

    - `rop_peaks`: number of peaks (`find_peaks` with `prominence`);
    - `rop_peak_axial`: x/length of the highest peak (0 basal, 1 apical), NaN without peaks;
    - `rop_peak_lateral`: y/width of the highest peak (0.5 = centre line), NaN without peaks;
    - `auxin_gradient`: `(max A − min A)/max A`;
    - `t_equilibrium`, `residual`: from `sol` (a `RopSolution`), NaN if not given;
    - `rop_balance_error`: `rop_balance_error` with the rates `a`, `b`, `r`, `p`, `e` read from `params` (a
      `RopParams`, or anything with `b`, `r`, `p`; `a`, `e` default to 0), each a number or per compartment;
      NaN if not given.
    """
    peaks = find_peaks(mesh, Ra, prominence)
    A = np.broadcast_to(finite_field("auxin", auxin, mesh.n, allow_scalar=True), (mesh.n,))
    if peaks.size:
        x, y = mesh.centroids[peaks[0]]
        axial, lateral = x / mesh.length, y / mesh.width
    else:
        axial = lateral = float("nan")
    balance = (float("nan") if params is None
               else rop_balance_error(mesh, Ra, b=params.b, r=params.r, p=params.p, a=getattr(params, "a", 0.0),
                                      e=getattr(params, "e", 0.0), Ri=Ri))
    return {
        "rop_peaks": int(peaks.size),
        "rop_peak_axial": float(axial),
        "rop_peak_lateral": float(lateral),
        "auxin_gradient": float((A.max() - A.min()) / A.max()) if A.max() > 0 else 0.0,
        "t_equilibrium": float(sol.t_equilibrium) if sol is not None else float("nan"),
        "residual": float(sol.residual) if sol is not None else float("nan"),
        "rop_balance_error": balance,
    }
