"""Shared test helpers."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# ../shared/data beside the clone (CI and sessions lay it out this way)
SHARED_DATA = Path(os.environ.get("SYMETER_SHARED_DATA", ROOT.parent / "shared" / "data"))
SYMETERD = Path(sys.executable).parent / "symeterd"


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        raise FileNotFoundError(f"real captures not found at {SHARED_DATA}; set SYMETER_SHARED_DATA")
    return SHARED_DATA
