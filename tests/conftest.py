"""Fixtures shared by every test module: the repository root and the benchmark task of sys2d."""

import os
from pathlib import Path

import pytest

from tests.paths import ROOT

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture
def root() -> Path:
    return ROOT


@pytest.fixture
def spec2d() -> Path:
    return ROOT / "specs" / "sys2d_phi2.toml"
