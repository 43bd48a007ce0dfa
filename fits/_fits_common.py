"""Shared helpers of the fit scripts: argument parsing, output paths, result line.

Named apart from `benchmarks/_common.py`: the tests import scripts of both folders into one process, where a
second module called `_common` would be the first one's (whichever was imported first).
"""

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import rhjax  # noqa: E402,F401  (float64)
from rhjax.errors import RhjaxError  # noqa: E402


class Parser(argparse.ArgumentParser):
    """argparse's parser whose arguments are checked in full before a script computes anything (made by
    `parser`, which adds `--quick` and `--out`).

    `add_check(fn)`: `fn(args)` runs after parsing and raises an rhjax error (`rhjax.errors.check_real`, …,
    naming the option) for a bad value; the `--out` folder is then checked to be writable. Every bad argument,
    argparse's own (`--replicates abc`) or a failed check (`--replicates 1`), ends the script as the `rhjax`
    command line does: one line `SCRIPT: error: ...` on stderr and exit status 2.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._checks = []

    def add_check(self, check) -> None:
        self._checks.append(check)

    def parse_args(self, args=None, namespace=None):
        parsed = super().parse_args(args, namespace)
        try:
            for check in self._checks:
                check(parsed)
            # last: it creates the folder, which a refused argument should not leave behind
            _check_out(parsed, Path(self.prog).stem)
        except RhjaxError as exc:
            self.error(str(exc))
        return parsed

    def error(self, message):
        # one line, as `rhjax` reports a bad argument (rhjax/cli.py), instead of argparse's usage block
        self.exit(2, f"{self.prog}: error: {message}\n")


def _check_out(args, name: str) -> None:
    """The script's `NAME.h5` can be written in the `--out` folder: found before the run, not when it saves."""
    from rhjax.io import check_writable  # noqa: PLC0415

    check_writable(_folder(args) / f"{name}.h5")


def parser(description: str) -> Parser:
    p = Parser(description=description)
    p.add_argument("--quick", action="store_true", help="coarse mesh / few points: a fast smoke run")
    p.add_argument("--out", default=None, help="output folder (default fits/out)")
    return p


def _folder(args) -> Path:
    return Path(args.out or Path(__file__).resolve().parent / "out")


def out_dir(args) -> Path:
    d = _folder(args)
    d.mkdir(parents=True, exist_ok=True)
    return d


def report(result: dict) -> None:
    """Print the machine-readable result line (tests parse it)."""
    print("RESULT " + json.dumps(result, default=float))
