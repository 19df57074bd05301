"""The learning stage: the task's data (simulated or the user's file) → the learned, calibrated model.

Its artifact is a :class:`~dkl2prism.learning.LearnedModel`, stored as the run directory's ``model/``
folder (what ``dkl2prism validate`` and users load), with ``model.key`` naming the key it was trained
under and an empty stage record for the manifest.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from dkl2prism.config import Task
from dkl2prism.data import Dataset, load_data_file, simulate, split_for_task
from dkl2prism.io.atomic import atomic_write_text
from dkl2prism.io.rundir import RunDir
from dkl2prism.report import ProgressCallback
from dkl2prism.stage import code_digest, file_digest, stage_key, tree_digest

MODEL_DIR = "model"
MODEL_KEY = "model.key"  # which learn key the model in model/ was trained under


def load_data(task: Task) -> Dataset:
    """The task's data: its file (checked against the system), or simulated from the system with its seed."""
    path = task.data_path()
    if path is None:
        total = task.data.n_per_action + task.data.n_holdout
        return simulate(task.system, total, task.seed)
    data = load_data_file(path, task.system.dim)
    data.check_against(task.system, task.data.n_pred)
    return data


def pretrained_dir(task: Task) -> Path | None:
    """The pretrained model directory the task names (relative to the task file), or None."""
    if not task.model.pretrained:
        return None
    p = Path(task.model.pretrained)
    return p if p.is_absolute() or not task.source else Path(task.source).parent / p


def learn(task: Task, data: Dataset | None = None, progress: ProgressCallback | None = None) -> Any:
    """Train the task's model kind on its data (or load the pretrained model the task names)."""
    from dkl2prism.learning import load_model, train_model

    if (pretrained := pretrained_dir(task)) is not None:
        return load_model(pretrained)
    data = load_data(task) if data is None else data
    if progress is not None:
        progress(f"{len(data.x)} samples ({data.source})")
    d_a, d_pred, d_hold = split_for_task(data, task.data.n_per_action, task.data.n_pred, task.data.n_holdout, task.seed)
    return train_model(task.model, task.system, d_a, d_pred, d_hold, task.seed, progress=progress)


class LearnStage:
    """Task → LearnedModel (see the module docstring)."""

    name = "learn"
    title = "learning"

    def key(self, task: Task) -> str:
        """Everything the learned model depends on. It hashes the *contents* of the system file, of the data
        file and of a pretrained model directory, not their names: an edited models/sys2d.py (or a re-trained
        model at the same path) must not reuse the old model and its bounds."""
        X = task.system.state_space
        return stage_key("learn", task.system.name, X.lower, X.upper, task.system.noise_var,
                         list(task.system.action_names), dataclasses.asdict(task.data),
                         dataclasses.asdict(task.model), task.seed, file_digest(task.data_path()),
                         code_digest("learning", "data", "systems"),
                         file_digest(Path(task.system.source) if task.system.source else None),
                         tree_digest(pretrained_dir(task)))

    def describe(self, task: Task) -> str:
        if task.model.pretrained:
            return f"loading the pretrained {task.model.kind} model from {pretrained_dir(task)}"
        return f"training {task.model.kind} ({len(task.system.action_names)} actions)"

    def run(self, task: Task, progress: ProgressCallback) -> Any:
        return learn(task, progress=progress)

    def store(self, run_dir: RunDir, key: str, model: Any) -> None:
        key_file = run_dir.path / MODEL_KEY
        if key_file.exists():
            key_file.unlink()  # model/ is about to change: never leave a key naming another model
        model.save(run_dir.path / MODEL_DIR)
        atomic_write_text(key_file, key)
        run_dir.save_stage(self.name, key, {}, {"train_s": getattr(model, "train_s", None)})

    def restore(self, run_dir: RunDir, key: str, task: Task) -> Any:
        from dkl2prism.learning import load_model

        model_dir, key_file = run_dir.path / MODEL_DIR, run_dir.path / MODEL_KEY
        if not ((model_dir / "manifest.json").is_file() and key_file.is_file() and key_file.read_text() == key
                and run_dir.has_stage(self.name, key)):
            return None
        return load_model(model_dir)
