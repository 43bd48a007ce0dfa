"""Self-describing HDF5 result files, written atomically.

Layout (the contract later tools rely on):

* root attributes: `scene`, `rhjax_version`, `created` (ISO 8601, UTC), `kind`;
* group `params`: every scene parameter as an attribute; the attribute `_units` is a JSON object
  mapping parameter names to units;
* group `metrics`: one scalar dataset per metric, with a `description` attribute where known;
* one group per model (`mesh`, `rop`, `shell`, ...): arrays, each with `units`/`description` attributes
  where known.

A file is first written under a temporary name in the same folder, flushed and fsynced, then moved
over the destination with `os.replace`, so a run killed mid-write leaves either the previous file or
none, never a truncated one.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

import h5py
import numpy as np

from ._version import __version__


@contextlib.contextmanager
def atomic_h5(path: str | os.PathLike, mode: str = "w"):
    """Open `path` for writing through a temporary file that replaces it only on success.

    With `mode="a"` the existing file (if any) is copied first, so appends are atomic too.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        if mode == "a" and path.exists():
            with open(path, "rb") as src, open(tmp, "wb") as dst:
                dst.write(src.read())
            f = h5py.File(tmp, "a")
        else:
            f = h5py.File(tmp, "w")
        with f:
            yield f
            f.flush()
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _attr_value(value):
    if value is None:
        return "None"
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, float, str, np.integer, np.floating)):
        return value
    return json.dumps(value, default=str)


def write_result(
    path: str | os.PathLike,
    *,
    scene: str,
    kind: str,
    params: Mapping[str, object],
    metrics: Mapping[str, float],
    groups: Mapping[str, Mapping[str, np.ndarray]],
    units: Mapping[str, str] | None = None,
    descriptions: Mapping[str, str] | None = None,
) -> Path:
    """Write one scene result as a self-describing HDF5 file (atomically).

    **Main arguments:**

    - `path`: destination `.h5` file.
    - `scene`, `kind`: scene name and model kind (`rop`, `shell`, ...).
    - `params`: every parameter of the run, stored as attributes of group `params`.
    - `metrics`: scalar results, one dataset each in group `metrics`.
    - `groups`: `{group: {dataset: array}}` for the model fields.

    **Other arguments:**

    - `units`: units keyed by parameter name, metric name or `"group/dataset"`.
    - `descriptions`: same keys, free-text descriptions.
    """
    units = dict(units or {})
    descriptions = dict(descriptions or {})
    with atomic_h5(path) as f:
        f.attrs["scene"] = scene
        f.attrs["kind"] = kind
        f.attrs["rhjax_version"] = __version__
        f.attrs["created"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        g = f.create_group("params")
        for k, v in params.items():
            g.attrs[k] = _attr_value(v)
        g.attrs["_units"] = json.dumps({k: units[k] for k in params if k in units})
        g = f.create_group("metrics")
        for k, v in metrics.items():
            d = g.create_dataset(k, data=np.asarray(v))
            if k in units:
                d.attrs["units"] = units[k]
            if k in descriptions:
                d.attrs["description"] = descriptions[k]
        for gname, arrays in groups.items():
            g = f.require_group(gname)
            for k, v in arrays.items():
                d = g.create_dataset(k, data=np.asarray(v))
                key = f"{gname}/{k}"
                if key in units:
                    d.attrs["units"] = units[key]
                if key in descriptions:
                    d.attrs["description"] = descriptions[key]
    return Path(path)


def read_result(path: str | os.PathLike) -> dict:
    """Read a result file back into plain Python: `{attrs, params, metrics, <group>: {...}}`."""
    out: dict = {}
    with h5py.File(path, "r") as f:
        out["attrs"] = {k: _decode(v) for k, v in f.attrs.items()}
        for gname, g in f.items():
            if gname == "params":
                out["params"] = {k: _decode(v) for k, v in g.attrs.items() if k != "_units"}
                out["units"] = json.loads(g.attrs.get("_units", "{}"))
            elif gname == "metrics":
                out["metrics"] = {k: g[k][()].item() for k in g}
            else:
                out[gname] = {k: g[k][()] for k in g if isinstance(g[k], h5py.Dataset)}
    return out


def _decode(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v
