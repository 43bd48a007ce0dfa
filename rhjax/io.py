"""Files: every read and write of rhjax goes through here, and every failure becomes a `FileError`.

Result files are self-describing HDF5. Layout (the contract later tools rely on):

* root attributes: `scene`, `rhjax_version`, `created` (ISO 8601, UTC), `kind`;
* group `params`: every scene parameter as an attribute (a number, bool, string or array of numbers); the
  attributes `_units` and `_descriptions` are JSON objects mapping parameter names to units and to what each
  parameter means;
* group `metrics`: one scalar dataset per metric, with a `description` attribute where known;
* one group per model (`mesh`, `rop`, `shell`, ...): arrays, each with `units`/`description` attributes
  where known.

Writing (`atomic_path`, `atomic_h5`): a file (HDF5, PNG, VTU, report) is first written under a hidden
temporary name in the destination folder, flushed and fsynced, then moved over the destination with
`os.replace`; a run that fails or is interrupted leaves the previous file or none, never a truncated one,
and removes its temporary. A temporary left by a killed process (its name holds the pid) is removed by the
next write to the same file. Files get the usual mode (0666 less the umask, e.g. 0644).

One writer per file (`exclusive`): a lock file `NAME.lock` holds the writer's pid; a second process
refuses with that pid. Reading (`open_h5`, `read_result`): a missing file, a folder, a file that is not
HDF5, not written by rhjax, truncated or corrupt raises a `FileError` naming the file and the problem.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import json
import os
import secrets
import time
from collections.abc import Mapping
from pathlib import Path

import h5py
import numpy as np

from ._version import __version__
from .errors import FileError, ParameterError, RhjaxError

__all__ = ["atomic_h5", "atomic_path", "check_name", "check_writable", "exclusive", "open_h5", "read_result", "utc_now",
           "reading", "write_result"]


# ------------------------------------------------------------------------------------------------ errors


def _reason(exc: BaseException, writing: bool = False) -> str:
    """What an OS or HDF5 error means, in words."""
    code = getattr(exc, "errno", None)
    text = str(exc)
    if isinstance(exc, IsADirectoryError) or code == errno.EISDIR:
        return "is a folder, not a file"
    if isinstance(exc, (NotADirectoryError, FileExistsError)) or code in (errno.ENOTDIR, errno.EEXIST):
        return "a part of the path is a file, not a folder"
    if isinstance(exc, FileNotFoundError) or code == errno.ENOENT:
        return "the folder does not accept new files" if writing else "no such file"
    if isinstance(exc, PermissionError) or code in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"permission denied: the {'folder is not writable' if writing else 'file is not readable'}"
    if code == errno.ENAMETOOLONG:
        return "file name too long"
    if code == errno.ENOSPC:
        return "no space left on the device"
    low = text.lower()
    if "file signature not found" in low:
        return "not an HDF5 file"
    if "truncated" in low or "eof" in low:
        return "file is truncated"
    return f"corrupt or unreadable ({text.splitlines()[0] if text else type(exc).__name__})"


@contextlib.contextmanager
def reading(path, what: str = ""):
    """Turn OS/HDF5 errors raised while reading `what` of `path` into a `FileError`:
    `"r.h5: cannot read group 'mesh': file is truncated"`."""
    try:
        yield
    except RhjaxError:
        raise
    except (OSError, RuntimeError, KeyError, ValueError, TypeError) as exc:
        where = f"cannot read {what}: " if what else ""
        raise FileError(f"{path}: {where}{_reason(exc)}") from None


# ------------------------------------------------------------------------------------------------- names


def check_name(what: str, name, *, attribute: bool = False, reserved: Mapping[str, str] | None = None) -> str:
    """`name` when HDF5 stores it as given and reads it back under the same name, else `ParameterError` naming
    `what` (e.g. `"scan axis"`) and the rule: a non-empty string without NUL (HDF5 cuts a name there) and, for a
    group or dataset (not an `attribute`), without '/' (a path: it makes nested groups) and not '.' (the group
    itself). `reserved` maps the names the file uses for its own contents to what they hold."""
    rule = "a non-empty string without NUL" if attribute else "a non-empty string without '/' or NUL, other than '.'"
    if (not isinstance(name, str) or not name or "\0" in name
            or not attribute and ("/" in name or name == ".")):
        raise ParameterError(f"{what} name {name!r}: must be {rule}")
    if reserved and name in reserved:
        raise ParameterError(f"{what} name {name!r} is reserved: it is {reserved[name]}")
    return name


def _as_path(path, where: str = "") -> Path:
    # bytes are refused, not decoded: every other rhjax entry point (`check_call`) takes str or os.PathLike only
    try:
        text = os.fspath(path)
    except TypeError:
        text = None
    if not isinstance(text, str):
        prefix = f"{where}: " if where else ""
        raise ParameterError(f"{prefix}parameter 'path' = {path!r}: must be a file name (a str or os.PathLike), "
                             f"got {type(path).__name__}")
    return Path(text)


# ----------------------------------------------------------------------------------------------- writing


def _mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def check_writable(path) -> Path:
    """`path` as a `Path` once a file can be written there: its folder exists (created if need be) and is
    writable, and `path` itself is not a folder. `FileError` naming the file and the problem otherwise.
    Call it before a long computation, so the run does not fail at the end."""
    if str(path) == "":  # Path("") is the current folder, whose "name" is empty
        raise FileError("cannot write '': the file name is empty")
    path = _as_path(path)
    try:
        if path.is_dir() or path.name == "":
            raise IsADirectoryError(errno.EISDIR, "is a folder", str(path))
        if len(path.name.encode()) > 200:  # room for the temporary's prefix and suffix (NAME_MAX is 255)
            raise OSError(errno.ENAMETOOLONG, "file name too long")
        path.parent.mkdir(parents=True, exist_ok=True)
        probe = _temporary(path)  # a real write: permissions, read-only file systems, ACLs, quotas
        probe.touch()
        probe.unlink()
    except OSError as exc:
        raise FileError(f"cannot write {path}: {_reason(exc, writing=True)}") from None
    return path


#: Suffixes of a result file (`write_result`): HDF5. Another suffix is refused, so that a result cannot be named
#: like the figure beside it or the ParaView file `rhjax export` writes from it (`x.vtu` was overwritten by its
#: own export).
RESULT_SUFFIXES = (".h5", ".hdf5")


def utc_now() -> str:
    """The `created` attribute of every rhjax file: the time now, UTC, ISO 8601 to the second."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def check_result_path(path) -> Path:
    """`check_writable` for a result file, whose name must end in `.h5` or `.hdf5` (`FileError` otherwise)."""
    path = check_writable(path)
    if path.suffix.lower() not in RESULT_SUFFIXES:
        raise FileError(f"cannot write {path}: a result is an HDF5 file, name it FILE.h5 (or .hdf5)")
    return path


def _temporary(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp{path.suffix}")


def _temporaries(path: Path):
    return path.parent.glob(f".{path.name}.*.tmp{path.suffix}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale_temporaries(path: Path) -> None:
    """Temporaries of `path` whose writer (the pid in the name) no longer runs: left by a SIGKILL."""
    for tmp in _temporaries(path):
        try:
            pid = int(tmp.name[len(path.name) + 2:].split(".")[0])
        except ValueError:
            continue
        if pid != os.getpid() and not _alive(pid):
            with contextlib.suppress(OSError):
                tmp.unlink()


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path next to `path` (same suffix, so writers that infer the format from it work);
    on success it is fsynced and moved over `path`, on any failure it is removed and `path` is untouched.

    Example: `with atomic_path("fig.png") as tmp: fig.savefig(tmp)`.
    """
    path = check_writable(path)
    _remove_stale_temporaries(path)
    tmp = _temporary(path)
    try:
        try:
            yield tmp
        except OSError as exc:
            if exc.filename not in (str(tmp), tmp):
                raise
            raise FileError(f"cannot write {path}: {_reason(exc, writing=True)}") from None
        try:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            os.chmod(tmp, _mode())
            os.replace(tmp, path)
        except OSError as exc:
            raise FileError(f"cannot write {path}: {_reason(exc, writing=True)}") from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


@contextlib.contextmanager
def atomic_h5(path, mode: str = "w"):
    """Open `path` for writing as HDF5 through a temporary file that replaces it only on success.

    With `mode="a"` the existing file (if any) is copied first, so appends are atomic too.
    """
    with atomic_path(path) as tmp:
        try:
            if mode == "a" and Path(path).exists():
                with open(path, "rb") as src, open(tmp, "wb") as dst:
                    dst.write(src.read())
                f = h5py.File(tmp, "a")
            else:
                f = h5py.File(tmp, "w")
        except OSError as exc:
            raise FileError(f"cannot write {path}: {_reason(exc, writing=True)}") from None
        with f:
            yield f
            f.flush()


def _lock_pid(lock: Path) -> int | None:
    """The pid a lock file names; None when it is gone, 0 when it cannot be read as one."""
    try:
        return int(lock.read_text().strip() or 0)
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return 0


@contextlib.contextmanager
def exclusive(path):
    """Hold the lock `path.lock` (holding this pid) while the block writes `path`.

    A second process asking for the same file gets a `FileError` naming the holder's pid; a lock whose
    holder no longer runs (killed) is taken over.

    The lock appears with its pid already in it (written to a temporary, then hard-linked to the lock's name:
    atomic), so no process ever reads a half-made lock; one that cannot be read is held, not stale. Found by
    probing: created empty and filled after, a lock read empty by a second process at that instant was taken
    for a dead holder's and removed, and two processes held it at once (1 trial in 15 of 8 racing processes).
    A dead holder's lock is moved aside before it is replaced, and put back if what was moved turns out to be
    a live one; at the end only this process's own lock is removed.
    """
    path = check_writable(path)  # first: an empty name has no lock file name either
    lock = path.with_name(path.name + ".lock")
    me = os.getpid()
    mine = _temporary(lock)
    try:
        mine.write_text(f"{me}\n")
        os.chmod(mine, _mode())
        for _ in range(20):
            try:
                os.link(mine, lock)
                break
            except FileExistsError:
                pid = _lock_pid(lock)
                if pid is None:
                    continue  # removed meanwhile: try again
                if pid == 0:  # unreadable or empty (a lock of another program, or of an older rhjax being written)
                    time.sleep(0.05)
                    if _lock_pid(lock) == 0:
                        raise FileError(f"cannot lock {path}: {lock} exists but names no process; remove it if no "
                                        "other program writes the file") from None
                    continue
                if pid != me and _alive(pid):
                    raise FileError(f"{path} is being written by process {pid} (lock {lock}): wait for it to "
                                    "finish, or remove the lock if no such process runs") from None
                grave = lock.with_name(f".{lock.name}.{me}.{secrets.token_hex(4)}.stale")
                with contextlib.suppress(FileNotFoundError):
                    os.rename(lock, grave)  # atomic: of processes replacing one dead lock, one moves it
                    if _lock_pid(grave) != pid:  # a live lock made meanwhile was moved: put it back
                        with contextlib.suppress(FileExistsError):
                            os.link(grave, lock)
                    grave.unlink()
        else:
            raise FileError(f"cannot lock {path}: {lock} keeps reappearing")
    except OSError as exc:
        raise FileError(f"cannot write {path}: {_reason(exc, writing=True)}") from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            mine.unlink()
    try:
        yield path
    finally:
        if _lock_pid(lock) == me:
            with contextlib.suppress(FileNotFoundError):
                lock.unlink()


# ------------------------------------------------------------------------------------------------ reading


@contextlib.contextmanager
def open_h5(path, *, kind: str | None = None):
    """Open an rhjax HDF5 file for reading; `FileError` if it is missing, a folder, not HDF5, not written by
    rhjax (no `rhjax_version` attribute), of another `kind` (e.g. `"scan"`), truncated or corrupt."""
    path = _as_path(path, "open_h5")
    if path.is_dir():
        raise FileError(f"cannot read {path}: is a folder, not a file")
    with reading(path):
        f = h5py.File(path, "r")
    with f:
        with reading(path, "the root attributes"):
            version = f.attrs.get("rhjax_version")
            found = f.attrs.get("kind")
        if version is None:
            raise FileError(f"{path}: not an rhjax file (no 'rhjax_version' attribute)")
        # `!=` of an array attribute (a foreign file's) is an array, whose truth numpy refuses: compare strings
        if kind is not None and not (isinstance(found, str) and found == kind):
            raise FileError(f"{path}: holds a '{found}' result, not a '{kind}' file")
        yield f


#: Names a result file (or `read_result`'s answer) uses for its own contents: a model group of one of these
#: names would be read back in their place or not at all.
_RESULT_GROUPS = {"params": "the group of the parameters", "metrics": "the group of the metrics",
                  "attrs": "read_result's key for the root attributes",
                  "units": "read_result's key for the parameters' units",
                  "descriptions": "read_result's key for the parameters' descriptions"}
_PARAM_ATTRS = {"_units": "the attribute holding the parameters' units",
                "_descriptions": "the attribute holding the parameters' descriptions"}
_ROOT_ATTRS = {k: "an attribute write_result sets itself" for k in ("scene", "kind", "rhjax_version", "created")}


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _as_array(value):
    """`np.asarray(value)`, or None where numpy cannot make an array of it (a ragged list, an odd object)."""
    try:
        return np.asarray(value)
    except Exception:  # noqa: BLE001 - numpy raises ValueError, TypeError or whatever `__array__` raises
        return None


def _param_value(name: str, value):
    """The attribute stored for parameter `name`, which `read_result` gives back equal (a list or tuple of numbers
    as an array). None, dicts and lists of strings are refused: stored as text they would read back as a string."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, str) and "\0" not in value:  # h5py refuses a NUL in a string
        return value
    arr = None if value is None or isinstance(value, str) else _as_array(value)
    if arr is None or arr.dtype.kind not in "biuf":  # "O": an int beyond int64 too, which HDF5 cannot hold
        raise ParameterError(f"write_result: parameter '{name}' = {_short(value)}: must be a number, True/False, "
                             f"a string without NUL or an array of numbers, got {type(value).__name__}")
    return arr.item() if arr.ndim == 0 else arr


def _metric_value(name: str, value) -> np.ndarray:
    # read_result gives each metric back as one Python scalar (`.item()`): what it cannot give back is refused
    arr = None if isinstance(value, str) else _as_array(value)
    if arr is None or arr.ndim != 0 or arr.dtype.kind not in "biuf":
        got = f"an array of shape {arr.shape}" if arr is not None and arr.ndim else type(value).__name__
        raise ParameterError(f"write_result: metric '{name}' = {_short(value)}: must be one real number (NaN "
                             f"allowed) or True/False, got {got}")
    return arr


def _field_value(group: str, name: str, value) -> np.ndarray:
    arr = _as_array(value)
    if arr is None or arr.dtype.kind not in "biufc":  # what HDF5 stores natively and h5py reads back alike
        got = "a ragged sequence" if arr is None else f"dtype {arr.dtype}"
        raise ParameterError(f"write_result: group '{group}' dataset '{name}': must be an array of numbers or "
                             f"booleans, got {got}")
    return arr


def _mapping(name: str, value, *, optional: bool = False) -> Mapping:
    if value is None and optional:
        return {}
    if not isinstance(value, Mapping):
        none = " or None" if optional else ""
        raise ParameterError(f"write_result: parameter '{name}' must be a dict{none}, got {type(value).__name__}")
    return value


def _checked(scene, kind, params, metrics, groups, units, descriptions):
    """Every argument of `write_result` checked and converted before the file is opened: an argument the file
    cannot hold, or that `read_result` would not give back, is a `ParameterError` naming it."""
    for name, value in (("scene", scene), ("kind", kind)):
        if not isinstance(value, str) or not value or "\0" in value:
            raise ParameterError(f"write_result: parameter '{name}' = {_short(value)}: must be a non-empty string "
                                 "without NUL")
    if kind == "scan":  # open_h5(kind="scan") and a scan's resume would take the file for a scan
        raise ParameterError("write_result: parameter 'kind' = 'scan' is reserved for the files of run_scan")
    texts = {}
    for name, value in (("units", units), ("descriptions", descriptions)):
        texts[name] = dict(_mapping(name, value, optional=True))
        for k, v in texts[name].items():
            if not isinstance(v, str) or "\0" in v:
                raise ParameterError(f"write_result: parameter '{name}' entry {k!r} = {_short(v)}: must be a string "
                                     "without NUL")
    params = {check_name("write_result: parameter", k, attribute=True, reserved=_PARAM_ATTRS): _param_value(k, v)
              for k, v in _mapping("params", params).items()}
    metrics = {check_name("write_result: metric", k): _metric_value(k, v)
               for k, v in _mapping("metrics", metrics).items()}
    fields = {}
    for gname, arrays in _mapping("groups", groups).items():
        check_name("write_result: group", gname, reserved=_RESULT_GROUPS)
        if not isinstance(arrays, Mapping):
            raise ParameterError(f"write_result: group '{gname}' must be a dict of arrays, got "
                                 f"{type(arrays).__name__}")
        fields[gname] = {check_name(f"write_result: group '{gname}' dataset", k): _field_value(gname, k, v)
                         for k, v in arrays.items()}
    return params, metrics, fields, texts["units"], texts["descriptions"]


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
    notes: Mapping[str, str] | None = None,
) -> Path:
    """Write one scene result as a self-describing HDF5 file (atomically).

    **Main arguments:**

    - `path`: destination `.h5` (or `.hdf5`) file; its folder is created if need be.
    - `scene`, `kind`: scene name and model kind (`rop`, `shell`, ...; not `scan`).
    - `params`: every parameter of the run, stored as attributes of group `params`: numbers, True/False,
      strings, arrays of numbers (a list or tuple of numbers is read back as an array).
    - `metrics`: scalar results (a real number, NaN allowed, or True/False), one dataset each in group `metrics`.
    - `groups`: `{group: {dataset: array}}` for the model fields (arrays of numbers or booleans); a group may
      not be named `params`, `metrics`, `attrs` or `units`.

    **Other arguments:**

    - `units`: units keyed by parameter name, metric name or `"group/dataset"`.
    - `descriptions`: same keys, free-text descriptions.
    - `notes`: `{name: text}` about the run itself, stored as root attributes (e.g. `solver`: the direct solver
      that ran, which may differ from the one asked for where PARDISO is missing); not `scene`, `kind`,
      `rhjax_version` or `created`.

    Every argument is checked before the file is opened: `ParameterError` naming the one that is wrong.
    """
    _as_path(path, "write_result")  # a wrong type named as write_result's argument, before the file checks
    params, metrics, groups, units, descriptions = _checked(scene, kind, params, metrics, groups, units,
                                                            descriptions)
    notes = dict(_mapping("notes", notes, optional=True))
    for k, v in notes.items():
        check_name("write_result: note", k, attribute=True, reserved=_ROOT_ATTRS)
        if not isinstance(v, str) or "\0" in v:
            raise ParameterError(f"write_result: note {k!r} = {_short(v)}: must be a string without NUL")
    path = check_result_path(path)
    with atomic_h5(path) as f:
        f.attrs["scene"] = scene
        f.attrs["kind"] = kind
        f.attrs["rhjax_version"] = __version__
        f.attrs["created"] = utc_now()
        for k, v in notes.items():
            f.attrs[k] = v
        g = f.create_group("params")
        for k, v in params.items():
            g.attrs[k] = v
        g.attrs["_units"] = json.dumps({k: units[k] for k in params if k in units})
        # what each parameter means, as the metrics and fields have theirs (every ParamSpec has a description)
        g.attrs["_descriptions"] = json.dumps({k: descriptions[k] for k in params if k in descriptions})
        g = f.create_group("metrics")
        for k, v in metrics.items():
            d = g.create_dataset(k, data=v)
            if k in units:
                d.attrs["units"] = units[k]
            if k in descriptions:
                d.attrs["description"] = descriptions[k]
        for gname, arrays in groups.items():
            g = f.create_group(gname)
            for k, v in arrays.items():
                d = g.create_dataset(k, data=v)
                key = f"{gname}/{k}"
                if key in units:
                    d.attrs["units"] = units[key]
                if key in descriptions:
                    d.attrs["description"] = descriptions[key]
    return Path(path)


def read_result(path: str | os.PathLike) -> dict:
    """Read a result file back into plain Python: `{attrs, params, units, descriptions, metrics, <group>: {...}}`
    (`units` and `descriptions` those of the parameters, `{}` where the file has none); a scan file
    (`rhjax scan`, `run_scan`) as `{attrs, units, axes: {...}, results: {...}, done}` (its flat arrays as stored;
    `units` those of its root attributes, the fixed parameters).

    A parameter given as an array or a list is read back as an array; in a file written before rhjax checked
    its parameters, it (or a None) is the text it was stored as."""
    path = _as_path(path, "read_result")
    out: dict = {}
    with open_h5(path) as f:
        out["attrs"] = {k: _decode(v) for k, v in f.attrs.items() if k != "_units"}
        if "_units" in f.attrs:  # a scan's units of its root attributes (JSON, as a scene's parameters')
            out["units"] = json.loads(_decode(f.attrs["_units"]))
        for gname in f:
            with reading(path, f"group '{gname}'"):
                g = f[gname]
                if isinstance(g, h5py.Dataset):  # a scan's `done` mask lies at the root
                    out[gname] = g[()]
                elif gname == "params":
                    out["params"] = {k: _decode(v) for k, v in g.attrs.items() if k not in _PARAM_ATTRS}
                    out["units"] = json.loads(g.attrs.get("_units", "{}"))
                    # a file of an earlier rhjax has no descriptions: {}
                    out["descriptions"] = json.loads(g.attrs.get("_descriptions", "{}"))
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
