"""Atomic file outputs: a file is either absent, or complete.

Every output of dkl2prism goes through :func:`atomic_path` (or the two helpers built on it): the
content is written to a temporary file in the *same directory* as the target (so the final
``os.replace`` is a rename inside one file system, which POSIX makes atomic), flushed and fsync'ed,
then renamed onto the target; the directory is fsync'ed too so that the rename itself survives a
crash. If anything raises before the rename, the temporary file is removed and the target is left as
it was (absent, or its previous complete version). A reader therefore never sees a half-written file,
and an interrupted run leaves no truncated artifact behind.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path

TMP_PREFIX = ".tmp-"  # temporary files start with this; a crash can leave one behind, never a target


def _fsync_dir(directory: Path) -> None:
    # Make the rename durable. Not every platform/file system lets one open a directory: best effort.
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _create_temp(directory: Path, name: str) -> Path:
    # O_EXCL: never reuse someone else's file; mode 0o666 so that the umask applies as for open(),
    # unlike tempfile.mkstemp which would leave the final file readable by its owner only.
    for _ in range(100):
        tmp = directory / f"{TMP_PREFIX}{name}.{secrets.token_hex(6)}"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return tmp
    raise FileExistsError(f"could not create a temporary file in {directory}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it is fsync'ed and renamed onto ``path``.

    The caller writes the temporary path by any means (``open``, ``np.savez`` on a file object, a
    tool's ``-o`` option). If the body raises, the temporary file is deleted and the exception
    propagates; ``path`` is untouched. The parent directory must exist.
    """
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    tmp = _create_temp(directory, target.name)
    try:
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(f"nothing was written to the temporary file for {target}")
        _fsync_file(tmp)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    _fsync_dir(directory)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (UTF-8, ``\\n`` line ends on every platform)."""
    atomic_write_bytes(path, text.encode(encoding))


def write_json(path: str | os.PathLike[str], obj: object) -> None:
    """``obj`` as indented JSON, written atomically; numpy scalars and arrays become numbers and lists, NaN
    and infinity are written as JSON's usual NaN / Infinity (Python's json reads them back)."""
    import json

    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=True, default=_json_default) + "\n")


def _json_default(o: object) -> object:
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
