"""Atomic writes (io/atomic.py): nothing half-written, an interrupted overwrite keeps the old file, the umask
applies, savez file objects work."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from dkl2prism.io import (
    atomic_path,
    atomic_write_bytes,
    atomic_write_text,
)
from dkl2prism.io.atomic import TMP_PREFIX


def leftovers(d: Path) -> list[Path]:
    return [p for p in d.rglob("*") if p.name.startswith(TMP_PREFIX)]


def test_atomic_write_text_and_bytes(tmp_path: Path) -> None:
    atomic_write_text(tmp_path / "a.txt", "héllo\n")
    atomic_write_bytes(tmp_path / "b.bin", b"\x00\x01")
    assert (tmp_path / "a.txt").read_text(encoding="utf-8") == "héllo\n"
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01"
    atomic_write_text(tmp_path / "a.txt", "second")
    assert (tmp_path / "a.txt").read_text() == "second"
    assert not leftovers(tmp_path)
    # the umask applies as for open(): not the 0600 of tempfile.mkstemp
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~mask


def test_interrupted_write_leaves_no_file(tmp_path: Path) -> None:
    target = tmp_path / "out.txt"
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(target) as tmp:
            tmp.write_text("half of it")
            raise KeyboardInterrupt
    assert not target.exists()
    assert not leftovers(tmp_path)


def test_interrupted_overwrite_keeps_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "out.txt"
    atomic_write_text(target, "complete old version")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_path(target) as tmp:
            tmp.write_text("partial new")
            raise RuntimeError("boom")
    assert target.read_text() == "complete old version"
    assert not leftovers(tmp_path)


def test_atomic_path_works_with_savez_file_objects(tmp_path: Path) -> None:
    with atomic_path(tmp_path / "x.npz") as tmp, open(tmp, "wb") as f:
        np.savez(f, a=np.arange(3))
    with np.load(tmp_path / "x.npz") as z:
        assert z["a"].tolist() == [0, 1, 2]


