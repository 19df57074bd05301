"""Typed task configuration: the problem, the method, and the task file that holds both.

A task is a *problem* (:class:`Problem`: the system, its labelled regions, the LTLf formula) solved by a
*method* (:class:`Method`: seed, data sizes, model, grid, synthesis and refinement settings). Every one of
these dataclasses checks its own values when it is built, in Python or from a task file, so no invalid
one exists; :class:`Task` checks what ties problem and method together (the grid divides X, the regions lie
on it, a system without a simulator has a data file). In a task file (TOML) unknown keys are rejected with
the closest known key suggested, and wrong types name the key and the expected type.
"""

from __future__ import annotations

import dataclasses
import difflib
import numbers
import os
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dkl2prism.errors import ConfigError
from dkl2prism.systems import Box, System, load_system

MAX_RELAX_SUBBOXES = 4096  # prod(abstraction.relax_split): CROWN passes per cell

ModelKind = Literal["gp", "nngp", "nngp-l", "f-dkl", "f-dkl-l", "s-dkl", "s-dkl-l"]
NetworkLayout = Literal["shared", "per_output"]
SynthesisEngine = Literal["certified", "storm"]
NoGuaranteeAction = Literal["storm", "lowest"]
ComputeDevice = Literal["cpu", "cuda"]

MODEL_KINDS: tuple[str, ...] = typing.get_args(ModelKind)
NETWORK_LAYOUTS: tuple[str, ...] = typing.get_args(NetworkLayout)
SYNTHESIS_ENGINES: tuple[str, ...] = typing.get_args(SynthesisEngine)
NO_GUARANTEE_ACTIONS: tuple[str, ...] = typing.get_args(NoGuaranteeAction)
COMPUTE_DEVICES: tuple[str, ...] = typing.get_args(ComputeDevice)
# A Dask scheduler's address: tcp://host:port (or tls://, ucx://, inproc://), or host:port
_SCHEDULER_ADDRESS = re.compile(r"^((tcp|tls|ucx|inproc)://\S+|[A-Za-z0-9_.\-\[\]:]+:\d+)$")


@dataclass(frozen=True)
class DataConfig:
    n_per_action: int = 1000  # |D_a|: points per action that train the network
    n_pred: int = 100  # |D_pred| ⊂ D_a: the GP's points
    n_holdout: int = 2000  # held-out noisy points per action used for calibration
    file: str | None = None  # user data (CSV or NPZ with x, u, x+) instead of simulating

    def __post_init__(self) -> None:
        _check_fields(self, "data")
        if self.n_pred <= 0 or self.n_per_action <= 0:
            raise ConfigError(f"data.n_per_action and data.n_pred must be positive, got {self.n_per_action} "
                              f"and {self.n_pred}")
        if self.n_pred > self.n_per_action:
            raise ConfigError(
                f"data.n_pred = {self.n_pred} exceeds data.n_per_action = {self.n_per_action}; "
                "D_pred is a subset of D_a"
            )


@dataclass(frozen=True)
class ModelConfig:
    kind: ModelKind = "s-dkl"
    hidden: tuple[int, ...] = (64, 64)
    # "shared": one network n -> hidden -> n per action (the paper's); "per_output": one network
    # n -> hidden -> 1 per action and output, joined block-diagonally (learning/networks.py:
    # train_networks_per_output), which CROWN bounds far more tightly where outputs need different inputs.
    networks: NetworkLayout = "shared"
    # each network is C x + d + MLP(x): the least-squares linear fit plus an MLP of its residual
    # (learning/networks.py: with_linear_part); CROWN bounds it far more tightly where f is mostly linear
    # (BENCHMARKS.md: sys5d Q^? 66.60 → 37.28 %, Dubins 42.25 → 37.96 % initially). false: the plain MLP.
    linear_part: bool = True
    epochs: int = 200  # network pre-training epochs (stochastic mini-batches); with early stopping the limit
    batch_size: int = 64
    lr: float = 1e-3
    # Early stopping of the network pre-training (learning/networks.py: train_networks): this share of each
    # network's points is held out; each network keeps its best epoch on it, and once none has improved for
    # `patience` epochs the step size is annealed over `patience` more and training ends. Pays where data are
    # plentiful (Dubins, 10,000 points per action: pre-training 47 → 17 s, err_mu within 10 %; BENCHMARKS.md,
    # learning speed); with 1,000 points (sys2d) the networks never stop early and the 10 % held out cost
    # err_mu 13-18 %, so the default is 0: no hold-out, all `epochs` epochs on all points.
    val_fraction: float = 0.0
    patience: int = 10
    gp_steps: int = 150  # Adam steps on the exact marginal likelihood
    gp_lr: float = 0.1
    calibrate: bool = True  # held-out additive variance floor so that 2σ coverage is honest (learning/calibration.py)
    coverage_required: float = 0.93
    pretrained: str | None = None  # a saved model directory (relative to the task file) to start from

    def __post_init__(self) -> None:
        # kind and networks are Literal fields: checked against their choices here. The training settings
        # are checked where the model is trained (learning/model.py: _check_inputs), except the early-stopping
        # ones, new in issue 16, which are checked when the task is read.
        _check_fields(self, "model")
        if not 0 <= self.val_fraction < 1:
            raise ConfigError(f"model.val_fraction (the share of the network data held out for early stopping) "
                              f"must be in [0, 1), got {self.val_fraction}; 0 switches early stopping off")
        if self.patience < 1:
            raise ConfigError(f"model.patience (epochs without a better validation loss before the network "
                              f"pre-training stops) must be at least 1, got {self.patience}")


@dataclass(frozen=True)
class AbstractionConfig:
    grid_step: tuple[float, ...] | None = None  # defaults to the system's grid step
    truncation: float = 1e-9  # successors whose upper bound is below this are lumped (docs/soundness.md §2)
    # Sub-boxes per dimension on which each cell's network relaxation is also computed, for a tighter
    # output box (hull of theirs ∩ the cell's; bounds/crown.py: relax_network_split). None = one box per
    # cell. Costs prod(relax_split) CROWN passes per cell; refined cells are split the same way.
    relax_split: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        _check_fields(self, "abstraction")
        if self.relax_split is not None:
            k = self.relax_split
            if not k or any(v < 1 for v in k):
                raise ConfigError(
                    f"abstraction.relax_split must be a list of positive integers (sub-boxes per dimension), "
                    f"got {list(k)!r}"
                )
            if int(np.prod(k)) > MAX_RELAX_SUBBOXES:
                raise ConfigError(
                    f"abstraction.relax_split = {list(k)} asks for {int(np.prod(k))} CROWN passes per cell; "
                    f"at most {MAX_RELAX_SUBBOXES} are allowed (split only the dimensions that widen the output box)"
                )

    def relax_pieces(self, dim: int) -> tuple[int, ...]:
        """Sub-boxes per dimension for the network relaxation of a cell (all 1 without relax_split)."""
        if self.relax_split is None:
            return (1,) * dim
        if len(self.relax_split) != dim:
            raise ConfigError(
                f"abstraction.relax_split has {len(self.relax_split)} entries, X has dimension {dim}; "
                "give one number of sub-boxes per dimension"
            )
        return tuple(self.relax_split)


@dataclass(frozen=True)
class SynthesisConfig:
    threshold: float = 0.95  # Q^yes: p̌ ≥ threshold; Q^no: p̂ < threshold
    # A state counts as having no guarantee below this (the "lowest" rule, the (p̌≈0) column); with engine
    # "storm" also Storm's value-iteration precision.
    precision: float = 1e-6
    # "certified": Storm's strategy at storm_precision, improved until no action improves any product state
    # by more than 1e-10, with certified p̌, p̂ and p* (synthesis/certified.py); "storm": Storm's strategy at
    # `precision`, kept as it is (its p̌, p̂, p* still certified).
    engine: SynthesisEngine = "certified"
    storm_precision: float = 1e-3  # Storm's precision for the strategy the "certified" engine starts from
    # The "certified" engine hands Storm the product with every entry of upper bound below this lumped into
    # "truncated" (synthesis/prune.py): Storm only picks the starting strategy; the improvement and every
    # certificate run on the full product. 0 (the default) = Storm sees it all: on the measured products a
    # pruned model saves part of Storm's time but its strategy needs 4-8 improvement rounds instead of 1 (Dubins, 5D),
    # which costs more (BENCHMARKS.md, "A smaller model for Storm").
    storm_prune: float = 0.0
    # Which action the strategy takes where no action guarantees anything (the robust optimum p̌* ≤ precision;
    # synthesis/storm.py: lowest_rows_where_hopeless): "storm" = the action Storm's scheduler returns; "lowest" = the
    # lowest-index action, the rule of the paper's tool (its value iteration keeps the first of tied actions).
    # Changes p̂ there (so Q^no / Q^?), never p̌ by more than the precision.
    no_guarantee_action: NoGuaranteeAction = "storm"
    # After synthesis, tighten p̌ / p̂ of the SAME strategy with per-dimension ("orthogonally decoupled")
    # transition sets: the successor of one x is a product of 1-D Gaussians, not any distribution within the
    # joint cell intervals (synthesis/decoupled.py). Sound: a monotone iteration from the run's certified bounds
    # under an operator that is below the true one-step expectation. Opt-in because it costs more passes over
    # the product (Dubins: 5 s on the initial 25,600 cells, 33 s after 4 × 4,600 splits; 5D initial round:
    # 4-9 s a sweep, and its iteration creeps: capped there, decoupled_sweeps) and helps only where cells are
    # small against the noise in several dimensions at once (5D: Q^? 37.20 → 28.09 % initially; Dubins Q^?
    # 37.82 → 28.11 % initially, 14.76 → 9.82 % after four rounds; the 2D demo: no change).
    decoupled: bool = False
    # The decoupled step's budget per reachability problem (success, failure): at most this many sweeps of its
    # monotone iteration, fewer once no value moves by more than `decoupled_tolerance` in a sweep. Every iterate
    # is a sound bound (synthesis/decoupled.py), so a cap only leaves some tightening undone. The defaults are
    # the step's own (200, 1e-9): Dubins stops by the tolerance after 10-20 sweeps. 5D's iteration creeps
    # (8-9 s a sweep, still 1e-4 a sweep after 40), nearly all of its gain in the first 10 sweeps.
    decoupled_sweeps: int = 200
    decoupled_tolerance: float = 1e-9
    # Also run the strict certificate on the decoupled results, a cross-check that does not use the run's
    # bounds (its outcome goes into the record). The bounds are the monotone iteration's either way, sound by
    # its own argument; off saves its cost (5D initial round: 154 s, against 8-9 s a sweep).
    decoupled_check: bool = True

    def __post_init__(self) -> None:
        _check_fields(self, "synthesis")
        if self.decoupled_sweeps < 1:
            raise ConfigError(f"synthesis.decoupled_sweeps must be ≥ 1 (sweeps per problem of the decoupled "
                              f"step), got {self.decoupled_sweeps}")
        if not 0 <= self.decoupled_tolerance < 1:  # NaN fails the comparison too
            raise ConfigError(f"synthesis.decoupled_tolerance must be in [0, 1) (0: run all decoupled_sweeps), "
                              f"got {self.decoupled_tolerance}")
        if not 0 < self.threshold <= 1:
            raise ConfigError(f"synthesis.threshold must be in (0, 1], got {self.threshold}")
        if not 0 < self.precision < 1:
            raise ConfigError(f"synthesis.precision must be in (0, 1), got {self.precision}")
        if not 0 < self.storm_precision < 1:
            raise ConfigError(f"synthesis.storm_precision must be in (0, 1), got {self.storm_precision}")
        if not 0 <= self.storm_prune < 1:
            raise ConfigError(f"synthesis.storm_prune must be in [0, 1) (0 turns pruning off), got {self.storm_prune}")


@dataclass(frozen=True)
class RefineConfig:
    rounds: int = 0
    count: int = 200  # cells split per round
    # Bound both halves of every undecided cell and take one Bellman step before choosing (refinement/lookahead.py):
    # on Dubins S-DKL about 0.7 points less Q^? after two rounds, for 20-50 s more per round.
    look_ahead: bool = False

    def __post_init__(self) -> None:
        _check_fields(self, "refine")
        if self.rounds < 0 or self.count <= 0:
            raise ConfigError(f"refine.rounds must be ≥ 0 and refine.count > 0, got rounds = {self.rounds}, "
                              f"count = {self.count}")


@dataclass(frozen=True)
class ComputeConfig:
    """Where the bounding stages run. None of these settings changes a number the run computes on the CPU
    (the Dask path gives bit-identical results, tested), so none is part of a stage's cache key except the
    device, whose float64 products may round differently from the CPU's (still soundly: the bounds' rounding
    allowances hold for any summation order)."""

    # "none": one process, no Dask import (the default); "local": a dask.distributed LocalCluster of
    # `workers` processes on this machine; otherwise the address of a running Dask scheduler.
    scheduler: str = "none"
    workers: int = 2  # worker processes of a "local" cluster (one thread each)
    device: ComputeDevice = "cpu"  # torch device of the CROWN and kernel-bound products

    def __post_init__(self) -> None:
        _check_fields(self, "compute")
        if self.scheduler not in ("none", "local") and not _SCHEDULER_ADDRESS.match(self.scheduler):
            raise ConfigError(
                f"compute.scheduler must be 'none', 'local' or a Dask scheduler address such as "
                f"'tcp://10.0.0.5:8786', got {self.scheduler!r}"
            )
        if self.workers < 1:
            raise ConfigError(f"compute.workers must be ≥ 1, got {self.workers}")

    @property
    def uses_dask(self) -> bool:
        return self.scheduler != "none"


@dataclass(frozen=True)
class UserSystemConfig:
    """A system given by numbers only (no simulator): for a task built from a data file."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    noise_var: tuple[float, ...]
    actions: tuple[str, ...]
    name: str | None = None  # the system's name in the summary (default: the task file's name)
    grid_step: tuple[float, ...] | None = None  # the grid step used where [abstraction] gives none

    def __post_init__(self) -> None:
        _check_fields(self, "system")


@dataclass(frozen=True)
class Method:
    """How a problem is solved: everything of a task but the system, the regions and the formula."""

    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    abstraction: AbstractionConfig = field(default_factory=AbstractionConfig)
    synthesis: SynthesisConfig = field(default_factory=SynthesisConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    compute: ComputeConfig = field(default_factory=ComputeConfig)

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral):
            raise ConfigError(f"'seed' must be an integer, got {type(self.seed).__name__} {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))
        for name, cls in _METHOD_SECTIONS.items():
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"Method.{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}")


_METHOD_SECTIONS: dict[str, type] = {"data": DataConfig, "model": ModelConfig, "abstraction": AbstractionConfig,
                                     "synthesis": SynthesisConfig, "refine": RefineConfig,
                                     "compute": ComputeConfig}


@dataclass(frozen=True, eq=False)
class Problem:
    """What is to be solved: the system, its labelled regions (each a proposition of the formula: a tuple
    of boxes inside X, lower-case identifier names, pairwise disjoint) and the LTLf formula."""

    system: System
    formula: str
    regions: dict[str, tuple[Box, ...]]

    def __post_init__(self) -> None:
        if not isinstance(self.system, System):
            raise ConfigError(f"Problem.system must be a System, got {type(self.system).__name__}")
        if not isinstance(self.formula, str) or not self.formula.strip():
            raise ConfigError("'formula' must be a non-empty LTLf string such as \"G(!b) & F(a)\"")
        if not isinstance(self.regions, dict) or not self.regions:
            raise ConfigError("[regions] must be a table mapping each proposition to a list of boxes")
        X = self.system.state_space
        regions: dict[str, tuple[Box, ...]] = {}
        for name, boxes in self.regions.items():
            if not isinstance(name, str) or not name.isidentifier() or not name.islower():
                raise ConfigError(f"region name '{name}' must be a lower-case identifier (it is an LTLf proposition)")
            if not isinstance(boxes, list | tuple) or not boxes:
                raise ConfigError(f"regions.{name} must be a non-empty list of boxes [[lo, hi], ...]")
            for i, box in enumerate(boxes):
                where = f"regions.{name}[{i}]"
                if not isinstance(box, Box):
                    raise ConfigError(f"{where} must be a Box, got {type(box).__name__}")
                if box.dim != X.dim:
                    raise ConfigError(f"{where} has dimension {box.dim}, X has dimension {X.dim}; "
                                      "give one interval [lo, hi] per dimension")
                if np.any(box.lower < X.lower - 1e-12) or np.any(box.upper > X.upper + 1e-12):
                    raise ConfigError(
                        f"{where} = {_intervals(box)} is not inside X = {_intervals(X)}; clip it to X"
                    )
            regions[name] = tuple(boxes)
        _check_overlaps(regions)
        object.__setattr__(self, "regions", regions)  # a copy: later changes to the caller's dict bypass no check

    def __eq__(self, other: object) -> bool:
        # Box and System hold arrays, which the generated __eq__ cannot compare; these keys are what they mean.
        if not isinstance(other, Problem):
            return NotImplemented
        return _problem_key(self) == _problem_key(other)

    __hash__ = None  # type: ignore[assignment]  # equal problems need not be one object; regions is a dict


def _intervals(box: Box) -> list[list[float]]:
    return [[lo, hi] for lo, hi in zip(box.lower.tolist(), box.upper.tolist(), strict=True)]


def _problem_key(p: Problem) -> tuple[Any, ...]:
    """What System's own equality compares (dynamics and source excluded), then the formula and regions."""
    s = p.system
    step = None if s.default_grid_step is None else tuple(float(v) for v in s.default_grid_step)
    return (s.name, _intervals(s.state_space), tuple(s.action_names), s.noise_var.tolist(), step, p.formula,
            [(name, [_intervals(b) for b in boxes]) for name, boxes in p.regions.items()])


def _check_overlaps(regions: dict[str, tuple[Box, ...]]) -> None:
    names = list(regions)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            for ba in regions[a]:
                for bb in regions[b]:
                    inter = np.minimum(ba.upper, bb.upper) - np.maximum(ba.lower, bb.lower)
                    if np.all(inter > 1e-12):
                        raise ConfigError(
                            f"regions '{a}' and '{b}' overlap on a set of positive volume "
                            f"({ba.lower.tolist()}..{ba.upper.tolist()} and {bb.lower.tolist()}..{bb.upper.tolist()}); "
                            "a cell gets the propositions of one region: make them disjoint"
                        )


@dataclass(frozen=True)
class Task:
    """A problem, the method that solves it, and a name (the run directory's default name). Built in Python
    or by :func:`load_task`; the constructor checks what ties problem and method together."""

    name: str
    problem: Problem
    method: Method = field(default_factory=Method)
    source: str = field(default="", compare=False)  # the task file it came from ("" when built in Python)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"'name' must be a non-empty string, got {self.name!r}")
        if not isinstance(self.problem, Problem):
            raise ConfigError(f"Task.problem must be a Problem, got {type(self.problem).__name__}")
        if not isinstance(self.method, Method):
            raise ConfigError(f"Task.method must be a Method, got {type(self.method).__name__}")
        if not self.system.has_simulator and self.data.file is None:
            raise ConfigError(f"task '{self.name}': a system given by numbers needs data.file (there is no simulator)")
        self.abstraction.relax_pieces(self.system.dim)  # checks relax_split's length against X's dimension
        check_grid(self)

    # The problem's and the method's parts, under the names the stages use.
    @property
    def system(self) -> System:
        return self.problem.system

    @property
    def formula(self) -> str:
        return self.problem.formula

    @property
    def regions(self) -> dict[str, tuple[Box, ...]]:
        return self.problem.regions

    @property
    def seed(self) -> int:
        return self.method.seed

    @property
    def data(self) -> DataConfig:
        return self.method.data

    @property
    def model(self) -> ModelConfig:
        return self.method.model

    @property
    def abstraction(self) -> AbstractionConfig:
        return self.method.abstraction

    @property
    def synthesis(self) -> SynthesisConfig:
        return self.method.synthesis

    @property
    def refine(self) -> RefineConfig:
        return self.method.refine

    @property
    def compute(self) -> ComputeConfig:
        return self.method.compute

    @property
    def grid_step(self) -> np.ndarray:
        step = self.abstraction.grid_step or self.system.default_grid_step
        if step is None:
            raise ConfigError(f"task '{self.name}': give [abstraction] grid_step (one step per dimension)")
        return np.asarray(step, dtype=np.float64)

    def with_model_kind(self, kind: str) -> Task:
        """The task with another model kind (checked: an unknown kind raises ConfigError)."""
        # ModelConfig's constructor checks the kind, whatever its static type says.
        return self._with_method(model=dataclasses.replace(self.model, kind=typing.cast(ModelKind, kind)))

    def with_refinement(self, rounds: int | None, count: int | None) -> Task:
        """The task with other refinement rounds and/or cells per round (None keeps the value; checked)."""
        refine = dataclasses.replace(
            self.refine,
            rounds=self.refine.rounds if rounds is None else rounds,
            count=self.refine.count if count is None else count,
        )
        return self._with_method(refine=refine)

    def with_compute(self, scheduler: str | None = None, workers: int | None = None,
                     device: str | None = None) -> Task:
        """The task with other compute settings (None keeps the value; checked). Giving ``workers`` alone
        to a task that runs in one process asks for a local cluster of that many workers."""
        c = self.compute
        if scheduler is None and workers is not None and not c.uses_dask:
            scheduler = "local"
        compute = dataclasses.replace(
            c, scheduler=c.scheduler if scheduler is None else scheduler,
            workers=c.workers if workers is None else workers,
            device=c.device if device is None else typing.cast(ComputeDevice, device))
        return self._with_method(compute=compute)

    def _with_method(self, **sections: Any) -> Task:
        return dataclasses.replace(self, method=dataclasses.replace(self.method, **sections))

    def data_path(self) -> Path | None:
        if self.data.file is None:
            return None
        return self._beside_source(self.data.file)

    def _beside_source(self, name: str) -> Path:
        """A path the task file gives, relative to that file's folder (the working directory without one)."""
        p = Path(name)
        return p if p.is_absolute() else Path(self.source).parent / p

    def to_toml(self) -> str:
        """The task as task-file text that :func:`load_task` reads back to an equal task wherever the text is
        written: the system file, the data file and a pretrained model are named by absolute paths, and a
        system without a system file is written as a [system] table of its numbers (a simulator built in
        Python is not: such a task reads back as one without a simulator, which needs data.file)."""
        system = self.system
        lines = ["# a task file written by dkl2prism (Task.to_toml)",
                 f"name = {_toml_value(self.name)}", f"formula = {_toml_value(self.formula)}",
                 f"seed = {_toml_value(self.seed)}"]
        if system.source:
            lines.append(f"system = {_toml_value(os.path.abspath(system.source))}")
        else:
            lines += ["", "[system]"]
            if system.has_simulator:
                lines.append("# the simulator was built in Python without a system file: it is not written here")
            lines += [f"name = {_toml_value(system.name)}",
                      f"lower = {_toml_value(system.state_space.lower.tolist())}",
                      f"upper = {_toml_value(system.state_space.upper.tolist())}",
                      f"noise_var = {_toml_value(system.noise_var.tolist())}",
                      f"actions = {_toml_value(list(system.action_names))}"]
            if system.default_grid_step is not None:
                lines.append(f"grid_step = {_toml_value([float(v) for v in system.default_grid_step])}")
        lines += ["", "[regions]"]
        lines += [f"{_toml_key(name)} = {_toml_value([_intervals(b) for b in boxes])}"
                  for name, boxes in self.regions.items()]
        absolute = {("data", "file"), ("model", "pretrained")}
        for section in _METHOD_SECTIONS:
            config = getattr(self.method, section)
            lines += ["", f"[{section}]"]
            for f in dataclasses.fields(config):
                value = getattr(config, f.name)
                if value is None:  # TOML has no null: leaving the key out gives None (every such default is None)
                    continue
                if (section, f.name) in absolute:
                    value = os.path.abspath(self._beside_source(value))
                lines.append(f"{f.name} = {_toml_value(value)}")
        return "\n".join(lines) + "\n"


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else _toml_value(key)


def _toml_value(value: Any) -> str:
    """A TOML literal for the values a task holds: booleans, integers, floats, strings and lists of them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # the shortest text that reads back to the same float; inf and nan as TOML writes them
    if isinstance(value, str):
        # a basic string: escape the quote, the backslash and the control characters TOML forbids raw
        return '"' + "".join(
            f"\\{c}" if c in '"\\' else f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F else c for c in value
        ) + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML literal for {type(value).__name__} {value!r}")


# ---------------------------------------------------------------------------------------------------
# Checking field values against their annotations; strict loading of dataclasses from TOML tables


def _closest(key: str, known: list[str]) -> str:
    match = difflib.get_close_matches(key, known, n=1)
    return f" (did you mean '{match[0]}'?)" if match else f" (known keys: {', '.join(known)})"


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp)).replace("typing.", "")


_FIELD_TYPES: dict[type, dict[str, Any]] = {}


def _field_types(cls: type) -> dict[str, Any]:
    """The resolved annotations of a config dataclass (the module's annotations are strings)."""
    if cls not in _FIELD_TYPES:
        _FIELD_TYPES[cls] = typing.get_type_hints(cls)
    return _FIELD_TYPES[cls]


def _check_fields(config: Any, section: str) -> None:
    """Check every field of the frozen dataclass ``config`` against its annotation (types, Literal choices)
    and store the checked values (lists as tuples, integers as floats where a float is meant)."""
    types_ = _field_types(type(config))
    for f in dataclasses.fields(config):
        object.__setattr__(config, f.name, _coerce(getattr(config, f.name), types_[f.name], f"{section}.{f.name}"))


def _choice_error(key: str, value: Any, choices: tuple[str, ...]) -> str:
    match = difflib.get_close_matches(value, choices, n=1) if isinstance(value, str) else []
    hint = f" (did you mean '{match[0]}'?)" if match else ""
    if key == "model.kind":  # the message a misspelt kind has always had (tests and users rely on it)
        return f"{key}: unknown model kind {value!r}{hint}; choose from {', '.join(choices)}"
    return f"{key} must be one of {', '.join(map(repr, choices))}, got {value!r}{hint}"


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against the annotation ``tp`` of the field ``key`` (e.g. "data.n_pred") and convert
    lists to tuples and integers to floats where a float is meant."""
    where = f"'{key}'"
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: unexpected value {value!r}")
    if origin is Literal:
        choices = typing.get_args(tp)
        if isinstance(value, str) and value in choices:
            return value
        raise ConfigError(_choice_error(key, value, choices))
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} must be a list, got {type(value).__name__} {value!r}")
        (elem,) = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return tuple(_coerce(v, elem, f"{key}[{i}]") for i, v in enumerate(value))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ConfigError(f"{where} must be a number, got {type(value).__name__} {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ConfigError(f"{where} must be an integer, got {type(value).__name__} {value!r}")
        return int(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {type(value).__name__} {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported type {_type_name(tp)}")


def build_dataclass(cls: Any, table: Any, where: str) -> Any:
    """Build the frozen dataclass ``cls`` from a TOML table, rejecting unknown keys."""
    if not isinstance(table, dict):
        raise ConfigError(f"[{where}] must be a table, got {type(table).__name__}")
    hints = _field_types(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in table:
        if key not in fields:
            raise ConfigError(f"unknown key '{key}' in [{where}]{_closest(key, list(fields))}")
    kwargs = {}
    for name, f in fields.items():
        if name in table:
            kwargs[name] = _coerce(table[name], hints[name], f"{where}.{name}")
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"missing required key '{name}' in [{where}]")
    return cls(**kwargs)


# ---------------------------------------------------------------------------------------------------


def _parse_regions(table: Any, system: System) -> dict[str, tuple[Box, ...]]:
    """The [regions] table as boxes; what the boxes must satisfy (inside X, disjoint, ...) Problem checks."""
    if not isinstance(table, dict) or not table:
        raise ConfigError("[regions] must be a table mapping each proposition to a list of boxes")
    n = system.dim
    regions: dict[str, tuple[Box, ...]] = {}
    for name, boxes in table.items():
        if not isinstance(boxes, list) or not boxes:
            raise ConfigError(f"regions.{name} must be a non-empty list of boxes [[lo, hi], ...]")
        if boxes and all(isinstance(v, list) and len(v) == 2 and all(isinstance(t, int | float) for t in v)
                         for v in boxes) and len(boxes) == n and not any(isinstance(b[0], list) for b in boxes):
            boxes = [boxes]  # a single box written without the outer list
        out = []
        for i, b in enumerate(boxes):
            where = f"regions.{name}[{i}]"
            if not (isinstance(b, list) and len(b) == n and all(isinstance(iv, list) and len(iv) == 2 for iv in b)):
                raise ConfigError(f"{where} must be {n} intervals [lo, hi] (one per dimension), got {b!r}")
            try:
                lo = np.array([float(iv[0]) for iv in b])
                hi = np.array([float(iv[1]) for iv in b])
            except (TypeError, ValueError):
                raise ConfigError(f"{where} must contain numbers, got {b!r}") from None
            out.append(Box(lo, hi))
        regions[name] = tuple(out)
    return regions


def check_grid(task: Task) -> None:
    """The grid step must divide X, and every region must be a union of grid cells."""
    X = task.system.state_space
    step = task.grid_step
    if step.shape != (X.dim,):
        raise ConfigError(f"abstraction.grid_step has {step.size} entries, X has dimension {X.dim}")
    if np.any(step <= 0):
        raise ConfigError(f"abstraction.grid_step must be positive, got {step.tolist()}")
    counts = (X.upper - X.lower) / step
    if np.any(np.abs(counts - np.round(counts)) > 1e-9 * np.maximum(1, counts)):
        raise ConfigError(
            f"grid step {step.tolist()} does not divide X = {X.lower.tolist()}..{X.upper.tolist()} "
            f"(that gives {counts.tolist()} cells per dimension); choose a step that divides each side"
        )
    for name, boxes in task.regions.items():
        for i, b in enumerate(boxes):
            for side, v in (("lower", b.lower), ("upper", b.upper)):
                k = (v - X.lower) / step
                bad = np.abs(k - np.round(k)) > 1e-9 * np.maximum(1, np.abs(k))
                if np.any(bad):
                    d = int(np.argmax(bad))
                    raise ConfigError(
                        f"regions.{name}[{i}] {side} bound {v[d]} in dimension {d} is not on the grid "
                        f"(X starts at {X.lower[d]}, step {step[d]}); move it to a multiple of the step "
                        "so that no cell straddles the region boundary"
                    )


TOP_KEYS = ["name", "system", "formula", "seed", "regions", "data", "model", "abstraction", "synthesis", "refine",
            "compute"]


def load_task(path: str | Path) -> Task:
    """Read and check a task file."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"task file {p} does not exist")
    try:
        raw = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: TOML syntax error: {e}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p} is not a text file") from None
    return task_from_dict(raw, p)


def task_from_dict(raw: dict[str, Any], path: Path) -> Task:
    """The task of a parsed task file at ``path`` (which relative names are resolved against)."""
    for key in raw:
        if key not in TOP_KEYS:
            raise ConfigError(f"{path}: unknown key '{key}'{_closest(key, TOP_KEYS)}")
    for key in ("system", "formula", "regions"):
        if key not in raw:
            raise ConfigError(f"{path}: missing required key '{key}'")
    system = _load_system_entry(raw["system"], path)
    method = Method(
        seed=raw.get("seed", 0),
        data=build_dataclass(DataConfig, raw.get("data", {}), "data"),
        model=build_dataclass(ModelConfig, raw.get("model", {}), "model"),
        abstraction=build_dataclass(AbstractionConfig, raw.get("abstraction", {}), "abstraction"),
        synthesis=build_dataclass(SynthesisConfig, raw.get("synthesis", {}), "synthesis"),
        refine=build_dataclass(RefineConfig, raw.get("refine", {}), "refine"),
        compute=build_dataclass(ComputeConfig, raw.get("compute", {}), "compute"),
    )
    problem = Problem(system=system, formula=raw["formula"], regions=_parse_regions(raw["regions"], system))
    return Task(name=raw.get("name", path.stem), problem=problem, method=method, source=str(path))


def _load_system_entry(entry: Any, path: Path) -> System:
    if isinstance(entry, str):
        candidates = [Path(entry)] if entry.endswith(".py") else []
        candidates += [
            path.parent / entry,
            path.parent / f"{entry}.py",
            path.parent / Path(entry).name,  # a run directory keeps a copy of its system file
            path.parent.parent / "models" / f"{entry}.py",
            Path("models") / f"{entry}.py",
        ]
        for c in candidates:
            if c.is_file():
                return load_system(c)
        raise ConfigError(
            f"{path}: unknown system '{entry}': no models/{entry}.py found "
            "(name a benchmark in models/, a path to a system file, or a [system] table with a data file)"
        )
    usc = build_dataclass(UserSystemConfig, entry, "system")
    return System(
        name=path.stem if usc.name is None else usc.name,
        state_space=Box(np.array(usc.lower), np.array(usc.upper)),
        action_names=usc.actions,
        noise_var=np.array(usc.noise_var),
        dynamics=None,
        default_grid_step=usc.grid_step,
    )
