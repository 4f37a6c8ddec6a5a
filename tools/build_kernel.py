"""Build the compiled extensions (the elevation grid's kernel, symeterd/pipeline/_fusec.c) in
place, from their definition in pyproject.toml: for a checkout used through PYTHONPATH (a
worktree) with a Python whose package install points elsewhere. `make setup` /
`pip install -e .` build them for an installed checkout."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

from setuptools import Distribution, Extension

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    spec = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["ext-modules"]
    exts = [Extension(**{k.replace("-", "_"): v for k, v in e.items()}) for e in spec]
    dist = Distribution({"name": "symeterd", "ext_modules": exts, "script_args": ["build_ext", "--inplace"]})
    dist.parse_command_line()
    cmd = dist.get_command_obj("build_ext")
    cmd.build_temp = str(ROOT / "build" / "kernel")
    dist.run_commands()
    for e in exts:
        print("built", e.name, file=sys.stderr)


if __name__ == "__main__":
    import os

    os.chdir(ROOT)  # the sources are relative to the checkout
    main()
