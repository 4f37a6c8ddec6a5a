"""Regenerate config.toml from the schema in symeterd/config.py (defaults + one-line docs).

Section header comments are kept from the existing config.toml; a new section gets its name.
tests/unit/test_config.py checks that config.toml equals the schema defaults.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from symeterd.config import describe_schema  # noqa: E402


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"%s"' % v
    return repr(v)


def main() -> None:
    path = ROOT / "config.toml"
    lines = path.read_text().splitlines()
    heads: dict[str, str] = {}
    for i, line in enumerate(lines):
        m = re.match(r"^\[(.+)\]$", line)
        if m and i > 0 and lines[i - 1].startswith("#"):
            heads[m.group(1)] = lines[i - 1]
    out = lines[:4]
    current = None
    for key, doc, value in describe_schema():
        section, name = key.rsplit(".", 1)
        if section != current:
            if current is not None:
                out.append("")
            out.append(heads.get(section, f"# [{section}]"))
            out.append(f"[{section}]")
            current = section
        out.append(f"{f'{name} = {_fmt(value)}':<34} # {doc}")
    path.write_text("\n".join(out) + "\n")


if __name__ == "__main__":
    main()
