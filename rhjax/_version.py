"""The package version (also in pyproject.toml); a module of its own so that nothing inside rhjax imports the
public facade `rhjax/__init__`."""

__version__ = "0.1.0"
