"""`python -m rhjax` runs the same command line as the `rhjax` script."""

from rhjax.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
