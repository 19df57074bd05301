"""The run directory: everything a run produces, a content-addressed stage cache, and a manifest.

Layout of a run directory::

    task.toml           the task file as given (written by RunDir.create)
    environment.json    package versions, Python, machine, config hash (record_environment)
    stages/<name>/<key>.npz, <key>.json
                        one cached stage result: arrays, then metadata (key, files); the .json is
                        written after the .npz, so a stage counts as cached only once both are complete
    ...                 other outputs written through RunDir.write_text/write_bytes/path_for
    summary.json        the run's results (written by finish, or by the caller before write_manifest)
    manifest.json       written LAST, atomically, by write_manifest/finish: format version, package version, stages
                        with their keys and files, the other files

A directory with run files but no manifest is an *incomplete* run (interrupted, or still running):
:meth:`RunDir.open` refuses it unless ``allow_incomplete=True``, and :meth:`RunDir.create` on it
resumes, reusing every stage whose key still matches. Creating over a complete run first removes its
manifest, so that an interrupted rerun is again recognisable as incomplete.

Stage keys (:func:`stage_key`) are SHA-256 digests of the stage name, the run format version, the
package version and the stage's inputs (config sub-dicts, upstream stage keys, array bytes): a key
changes exactly when an input changes.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import fcntl
import hashlib
import importlib.metadata
import json
import os
import platform
import re
import sys
import warnings
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from dkl2prism.errors import RunDirError
from dkl2prism.io.atomic import TMP_PREFIX, atomic_path, atomic_write_bytes, atomic_write_text, write_json

RUN_FORMAT_VERSION = 1
MANIFEST = "manifest.json"
SUMMARY = "summary.json"
CONFIG = "task.toml"
ENVIRONMENT = "environment.json"
STAGES = "stages"
# What marks a (possibly incomplete) run directory: create() makes stages/ before anything else. A
# task.toml alone does not count, so that a user's folder holding one is never taken for a run.
LOCK = ".dkl2prism.lock"  # held (flock) by the process that writes the run; holds its PID
RUN_MARKERS = (STAGES, ENVIRONMENT, MANIFEST, LOCK)
STAGE_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*\Z")
ENV_PACKAGES = ("dkl2prism", "numpy", "scipy", "torch", "gpytorch", "stormpy", "ltlf2dfa", "matplotlib", "tqdm")


def package_version() -> str:
    """The installed dkl2prism version ('unknown' when run from a source tree that is not installed)."""
    try:
        return importlib.metadata.version("dkl2prism")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


# ---------------------------------------------------------------------------------------------------
# The lock of a run directory
# ---------------------------------------------------------------------------------------------------

_HELD: dict[Path, int] = {}  # run directories this process holds: the lock file's descriptor


def lock_run_dir(root: Path) -> None:
    """Take the lock of run directory ``root`` (created if missing) for writing, or raise RunDirError at once.

    An OS-level lock (flock) on ``root/.dkl2prism.lock``: the kernel releases it when the process ends, however
    it ends, so a killed run never leaves a stale lock. The file holds the PID of the holder, for the message.
    Taking a lock this process already holds is a no-op. Readers (``check``, ``load_run``) take no lock."""
    key = root.resolve()
    if key in _HELD:
        return
    try:
        fd = os.open(root / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise RunDirError(f"cannot write to run directory {root}: {err.strerror}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.read(fd, 64).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise RunDirError(f"{root} is in use by process {holder}; wait for it or choose another --out") from None
    os.ftruncate(fd, 0)
    os.write(fd, str(os.getpid()).encode())
    _HELD[key] = fd


@contextmanager
def run_dir_lock(root: Path) -> Iterator[None]:
    """:func:`lock_run_dir` for a block: released at its end unless this process already held it before."""
    held_before = root.resolve() in _HELD
    lock_run_dir(root)
    try:
        yield
    finally:
        if not held_before:
            unlock_run_dir(root)


def unlock_run_dir(root: Path) -> None:
    """Release the lock taken by :func:`lock_run_dir` (nothing if this process does not hold it)."""
    fd = _HELD.pop(root.resolve(), None)
    if fd is not None:
        os.close(fd)  # closing the descriptor releases the flock


# ---------------------------------------------------------------------------------------------------
# Stage keys
# ---------------------------------------------------------------------------------------------------


def _canonical(obj: Any) -> Any:
    """A JSON-able, order-independent form of config-like values (dataclasses, dicts, tuples, paths)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {"__dataclass__": type(obj).__name__,
                **{f.name: _canonical(getattr(obj, f.name)) for f in dataclasses.fields(obj)}}
    if isinstance(obj, Mapping):
        if not all(isinstance(k, str) for k in obj):
            raise TypeError("stage_key: dictionary keys must be strings")
        return {k: _canonical(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (str, bool, int, float)):
        return obj
    raise TypeError(f"stage_key: cannot hash a {type(obj).__name__}; pass config values, keys, bytes or arrays")


def stage_key(stage_name: str, *parts: Any) -> str:
    """SHA-256 (hex) of a stage's identity and inputs.

    ``parts`` may be config values (dataclasses, dicts, lists, str, numbers, None), upstream keys
    (str), ``bytes`` and numpy arrays (dtype, shape and C-order bytes are hashed). Each part is
    framed by a type tag and its length, so different part lists never produce the same stream.
    Floats are hashed through their exact ``repr``; dict key order does not matter.
    """
    h = hashlib.sha256()

    def frame(tag: bytes, payload: bytes) -> None:
        h.update(tag + len(payload).to_bytes(8, "little") + payload)

    frame(b"S", f"dkl2prism-stage/{RUN_FORMAT_VERSION}/{package_version()}/{stage_name}".encode())
    for part in parts:
        if isinstance(part, np.ndarray):
            if part.dtype == object:
                raise TypeError("stage_key: object arrays cannot be hashed")
            frame(b"A", f"{part.dtype.str}{part.shape}".encode())
            frame(b"a", np.ascontiguousarray(part).tobytes())
        elif isinstance(part, (bytes, bytearray, memoryview)):
            frame(b"B", bytes(part))
        else:
            text = json.dumps(_canonical(part), sort_keys=True, separators=(",", ":"), allow_nan=True)
            frame(b"J", text.encode())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------------
# Reading JSON with errors that name the file
# ---------------------------------------------------------------------------------------------------


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RunDirError(f"{path} does not exist") from None
    except (OSError, UnicodeDecodeError) as err:
        raise RunDirError(f"cannot read {what} {path}: {err}") from None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise RunDirError(
            f"{what} {path} is corrupted (invalid JSON at line {err.lineno}, column {err.colno}: {err.msg}); "
            "rerun the task into a fresh directory"
        ) from None
    if not isinstance(value, dict):
        raise RunDirError(f"{what} {path} is corrupted (expected a JSON object); rerun the task")
    return value


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


# ---------------------------------------------------------------------------------------------------
# The run directory
# ---------------------------------------------------------------------------------------------------


class RunDir:
    """A handle on one run directory. Construct with :meth:`create` or :meth:`open`."""

    def __init__(self, path: Path, manifest: dict[str, Any] | None, meta: dict[str, Any]) -> None:
        self.path = path
        self.manifest = manifest  # None while the run is incomplete
        self.meta = meta
        # every stage result the run used, by (name, key): a refined run uses each stage once per round
        self._stages: dict[tuple[str, str], dict[str, Any]] = {}
        self._files: dict[str, None] = {}
        self._loaded: dict[tuple[str, str], tuple[dict[str, np.ndarray], dict[str, Any]]] = {}
        if manifest is not None:
            for entry in manifest.get("stages", []):
                self._stages[(entry["name"], entry["key"])] = dict(entry)
            self._files.update((f, None) for f in manifest.get("files", []))

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | os.PathLike[str], config_text: str, meta: Mapping[str, Any] | None = None) -> RunDir:
        """Start (or resume) a run in ``path``: writes task.toml; the manifest comes at :meth:`finish`.

        A missing or empty directory is created. A directory holding a run (complete or not) is
        resumed: its manifest is removed first and cached stages stay usable. Any other non-empty
        directory is refused, so that a run never mixes its files with someone else's.
        """
        root = Path(path)
        if root.exists() and not root.is_dir():
            raise RunDirError(f"{root} exists and is not a directory; choose another output directory")
        if root.is_dir() and any(root.iterdir()) and not cls._looks_like_run(root):
            raise RunDirError(f"{root} is not empty and is not a dkl2prism run directory; choose an empty or new "
                              "output directory")
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise RunDirError(f"cannot create run directory {root}: {err.strerror}") from None
        lock_run_dir(root)  # before anything is changed: a second writer stops here
        if (root / MANIFEST).exists():
            cls._check_manifest(root, _read_json(root / MANIFEST, "run manifest"))  # never resume a foreign format
            (root / MANIFEST).unlink()  # from now on the directory is an incomplete run until finish()
        try:
            (root / STAGES).mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise RunDirError(f"cannot create run directory {root}: {err.strerror}") from None
        atomic_write_text(root / CONFIG, config_text)
        run = cls(root, None, dict(meta or {}))
        run._files[CONFIG] = None
        return run

    @classmethod
    def open(cls, path: str | os.PathLike[str], allow_incomplete: bool = False) -> RunDir:
        """Open an existing run directory; RunDirError if it is not one, is incomplete or incompatible."""
        root = Path(path)
        if not root.is_dir():
            raise RunDirError(f"{root} is not a directory (expected a dkl2prism run directory)")
        manifest_path = root / MANIFEST
        if not manifest_path.exists():
            if not cls._looks_like_run(root):
                raise RunDirError(f"{root} is not a dkl2prism run directory (it has no {MANIFEST} and no run "
                                  "files); pass the directory given to 'dkl2prism run --out'")
            if not allow_incomplete:
                raise RunDirError(f"{root} holds an incomplete run (no {MANIFEST}: the run was interrupted or is "
                                  "still running); rerun the task with the same --out to resume it")
            return cls(root, None, {})
        manifest = _read_json(manifest_path, "run manifest")
        cls._check_manifest(root, manifest)
        if (root / SUMMARY).exists():
            _read_json(root / SUMMARY, "run summary")  # a corrupted summary is reported now, naming the file
        return cls(root, manifest, dict(manifest.get("meta", {})))

    @staticmethod
    def _looks_like_run(root: Path) -> bool:
        return any((root / name).exists() for name in RUN_MARKERS)

    @staticmethod
    def _check_manifest(root: Path, manifest: dict[str, Any]) -> None:
        version = manifest.get("format_version")
        if manifest.get("format") != "dkl2prism-run" or not isinstance(version, int):
            raise RunDirError(f"{root / MANIFEST} is corrupted (not a dkl2prism run manifest); rerun the task")
        if version != RUN_FORMAT_VERSION:
            raise RunDirError(
                f"{root} was written by dkl2prism {manifest.get('package_version', '?')} in run format {version}; "
                f"this dkl2prism ({package_version()}) reads run format {RUN_FORMAT_VERSION}: rerun the task or use "
                "the dkl2prism version that wrote it"
            )
        if not isinstance(manifest.get("stages", []), list) or not isinstance(manifest.get("files", []), list):
            raise RunDirError(f"{root / MANIFEST} is corrupted (stages/files must be lists); rerun the task")

    @property
    def is_complete(self) -> bool:
        return self.manifest is not None

    # -- plain files ----------------------------------------------------------------------------
    def path_for(self, name: str) -> Path:
        """Where a run file lives (sub-directories are created); the name is recorded in the manifest.

        Write it with :func:`atomic_path` (or use :meth:`write_text`/:meth:`write_bytes`).
        """
        rel = Path(name)
        if rel.is_absolute() or ".." in rel.parts or not rel.parts or rel.parts[0] in (STAGES, MANIFEST):
            raise ValueError(f"run file name {name!r} must be relative, inside the run directory, not reserved")
        full = self.path / rel
        full.parent.mkdir(parents=True, exist_ok=True)
        self._files[rel.as_posix()] = None
        return full

    def write_text(self, name: str, text: str) -> Path:
        full = self.path_for(name)
        atomic_write_text(full, text)
        return full

    def write_bytes(self, name: str, data: bytes) -> Path:
        full = self.path_for(name)
        atomic_write_bytes(full, data)
        return full

    def write_json(self, name: str, obj: Any) -> Path:
        full = self.path_for(name)
        write_json(full, obj)
        return full

    # -- stage cache ----------------------------------------------------------------------------
    def _stage_paths(self, name: str, key: str) -> tuple[Path, Path]:
        if not STAGE_NAME_RE.match(name):
            raise ValueError(f"stage name {name!r}: use letters, digits, '_' and '-'")
        if not re.fullmatch(r"[0-9a-f]{16,128}", key):
            raise ValueError(f"stage key {key!r} is not a hex digest from stage_key()")
        d = self.path / STAGES / name
        return d / f"{key}.npz", d / f"{key}.json"

    def has_stage(self, name: str, key: str) -> bool:
        """True if stage ``name`` was saved with exactly this ``key`` and its files load.

        Self-healing: a stage whose files exist but do not load (truncated, empty, wrong content, another
        key) is not an error the user must fix by hand: its files are removed with one warning, and the
        stage counts as not cached, so the run recomputes it. What was loaded is kept for the
        :meth:`load_stage` that follows, so the files are read once."""
        npz, js = self._stage_paths(name, key)
        if not (npz.is_file() and js.is_file()):
            return False
        try:
            self._loaded[(name, key)] = self._read_stage(name, key)
        except RunDirError as err:
            warnings.warn(f"{err.args[0].split('; ')[0]}: recomputing the stage", stacklevel=2)
            npz.unlink(missing_ok=True)
            js.unlink(missing_ok=True)
            return False
        # the run uses this cached result: the manifest lists it
        self._stages[(name, key)] = {"name": name, "key": key, "files": [self._rel(npz), self._rel(js)]}
        return True

    def _rel(self, path: Path) -> str:
        return path.relative_to(self.path).as_posix()

    def save_stage(self, name: str, key: str, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None:
        """Cache a stage result: arrays to ``<key>.npz`` then metadata to ``<key>.json``, each atomic."""
        npz, js = self._stage_paths(name, key)
        for k, v in arrays.items():
            if not isinstance(v, np.ndarray) or v.dtype == object:
                raise TypeError(f"stage {name}: array {k!r} must be a numpy array of a plain dtype")
        npz.parent.mkdir(parents=True, exist_ok=True)
        named: dict[str, Any] = dict(arrays)
        with atomic_path(npz) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **named)  # a file object: np.savez would append '.npz' to a path
            with open(tmp, "rb") as f:  # just written: read back from the page cache
                digest = hashlib.file_digest(f, "sha256").hexdigest()
        record = {"name": name, "key": key, "files": [self._rel(npz), self._rel(js)],
                  "arrays": sorted(arrays), "sha256": digest, "saved": _now()}
        write_json(js, {"stage": record, "meta": dict(meta)})
        self._stages[(name, key)] = {k: record[k] for k in ("name", "key", "files")}

    def load_stage(self, name: str, key: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """The arrays and metadata saved by :meth:`save_stage` under ``key`` (RunDirError naming the file if
        they do not load; :meth:`has_stage` first recomputes such a stage instead)."""
        npz, js = self._stage_paths(name, key)
        loaded = self._loaded.pop((name, key), None)
        if loaded is None:
            if not (npz.is_file() and js.is_file()):
                raise RunDirError(f"stage {name!r} with key {key[:12]}… is not cached in {self.path}")
            loaded = self._read_stage(name, key)
        self._stages[(name, key)] = {"name": name, "key": key, "files": [self._rel(npz), self._rel(js)]}
        return loaded

    def _read_stage(self, name: str, key: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        npz, js = self._stage_paths(name, key)
        record = _read_json(js, f"stage {name!r} metadata")
        if record.get("stage", {}).get("key") != key or not isinstance(record.get("meta"), dict):
            raise RunDirError(f"stage metadata {js} is corrupted (wrong key); delete it to recompute the stage")
        recorded = record.get("stage", {}).get("sha256")  # absent in stages saved before digests were kept
        try:
            # our own file object, closed on every path (np.load leaves a path's file open when it fails)
            with open(npz, "rb") as f:
                if recorded is not None and hashlib.file_digest(f, "sha256").hexdigest() != recorded:
                    raise RunDirError(f"stage arrays {npz} are corrupted (their SHA-256 is not the one recorded "
                                      f"in {js.name}); delete the file to recompute the stage")
                f.seek(0)
                with np.load(f, allow_pickle=False) as z:
                    arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
            raise RunDirError(f"stage arrays {npz} are corrupted ({err}); delete the file to recompute the stage") \
                from None
        expected = record.get("stage", {}).get("arrays")
        if isinstance(expected, list) and sorted(arrays) != sorted(expected):
            raise RunDirError(f"stage arrays {npz} are corrupted (arrays {sorted(arrays)}, the metadata lists "
                              f"{sorted(expected)}); delete the file to recompute the stage")
        return arrays, record["meta"]

    # -- environment, summary, manifest ---------------------------------------------------------
    def record_environment(self) -> dict[str, Any]:
        """Write environment.json: package versions, Python, machine, and the config (text and hash)."""
        versions: dict[str, str | None] = {}
        for pkg in ENV_PACKAGES:
            try:
                versions[pkg] = importlib.metadata.version(pkg)
            except importlib.metadata.PackageNotFoundError:
                versions[pkg] = None
        config_path = self.path / CONFIG
        config_text = config_path.read_text(encoding="utf-8") if config_path.exists() else ""
        env = {
            "recorded": _now(),
            "python": sys.version,
            "python_executable": sys.executable,
            "packages": versions,
            "machine": {
                "platform": platform.platform(),
                "machine": platform.machine(),
                "processor": platform.processor(),
                "cpu_count": os.cpu_count(),
                "node": platform.node(),
            },
            "config_file": CONFIG,
            "config_sha256": hashlib.sha256(config_text.encode()).hexdigest(),
            "config": config_text,
        }
        self.write_json(ENVIRONMENT, env)
        return env

    def write_manifest(self, files: Sequence[str] = ()) -> dict[str, Any]:
        """Write manifest.json LAST (atomically): from now on the run is complete.

        ``files``: run files written directly into the directory (relative names), listed with the
        files written through :meth:`path_for`; every listed file must exist.
        """
        for name in files:
            self._files[Path(name).as_posix()] = None
        missing = [f for f in self._files if not (self.path / f).is_file()]
        if missing:
            raise RunDirError(f"cannot complete run {self.path}: listed file(s) {missing} do not exist")
        manifest = {
            "format": "dkl2prism-run",
            "format_version": RUN_FORMAT_VERSION,
            "package_version": package_version(),
            "finished": _now(),
            "meta": self.meta,
            "stages": list(self._stages.values()),
            "files": list(self._files),
            "file_bytes": {f: (self.path / f).stat().st_size for f in self._files},
        }
        write_json(self.path / MANIFEST, manifest)
        self.manifest = manifest
        return manifest

    def finish(self, summary: Mapping[str, Any] | None = None, files: Sequence[str] = ()) -> dict[str, Any]:
        """Write summary.json (if given), then the manifest (:meth:`write_manifest`)."""
        if summary is not None:
            self.write_json(SUMMARY, dict(summary))
        return self.write_manifest(files)

    def summary(self) -> dict[str, Any]:
        return load_summary(self.path)

    def stray_temporaries(self) -> list[Path]:
        """Temporary files left by a crash mid-write (never a target file): safe to delete."""
        return sorted(p for p in self.path.rglob(TMP_PREFIX + "*") if p.is_file())

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r}, complete={self.is_complete})"


def load_summary(path: str | os.PathLike[str]) -> dict[str, Any]:
    """summary.json of a complete run (``path``: the run directory or its summary.json)."""
    root = Path(path)
    if root.name == SUMMARY and not root.is_dir():
        root = root.parent
    RunDir.open(root)
    if not (root / SUMMARY).exists():
        raise RunDirError(f"run directory {root} has no {SUMMARY} (the run finished without a summary)")
    return _read_json(root / SUMMARY, "run summary")


__all__ = ["RUN_FORMAT_VERSION", "RunDir", "load_summary", "package_version", "stage_key"]
