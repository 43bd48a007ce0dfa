"""Shared helpers of the fit scripts: argument parsing, output paths, result line."""

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import rhjax  # noqa: E402,F401  (float64)


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="coarse mesh / few points: a fast smoke run")
    p.add_argument("--out", default=None, help="output folder (default fits/out)")
    return p


def out_dir(args) -> Path:
    d = Path(args.out or Path(__file__).resolve().parent / "out")
    d.mkdir(parents=True, exist_ok=True)
    return d


def report(result: dict) -> None:
    """Print the machine-readable result line (tests parse it)."""
    print("RESULT " + json.dumps(result, default=float))
