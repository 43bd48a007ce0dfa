"""Where rhjax keeps what a later process can reuse: compiled programs and relaxed cell meshes."""

from __future__ import annotations

import os


_TRUE = frozenset({"1", "true", "yes", "on"})


def cache_root() -> str | None:
    """rhjax's cache folder, `$XDG_CACHE_HOME/rhjax` (else `~/.cache/rhjax`): JAX's persistent compile cache
    (`jax/`, unless `JAX_COMPILATION_CACHE_DIR` chooses another) and `cell_mesh`'s Lloyd relaxations
    (`cell_mesh/`). None when `RHJAX_NO_CACHE` turns every cache off (`1`, `true`, `yes` or `on`, any case; `0`,
    `false`, `no`, `off` or empty keep it on). Read at each call, not at import."""
    if os.environ.get("RHJAX_NO_CACHE", "").strip().lower() in _TRUE:
        return None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "rhjax")


__all__ = ["cache_root"]
