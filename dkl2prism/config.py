"""Typed task configuration, loaded from TOML.

A task file names the *problem* (system, regions, formula) and the *method* settings (data sizes,
model, grid, synthesis, refinement). Unknown keys are rejected with the closest known key suggested;
wrong types name the key and the expected type.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dkl2prism.errors import ConfigError
from dkl2prism.systems import Box, System, load_system

MAX_RELAX_SUBBOXES = 4096  # prod(abstraction.relax_split): CROWN passes per cell

MODEL_KINDS = ("gp", "nngp", "nngp-l", "f-dkl", "f-dkl-l", "s-dkl", "s-dkl-l")
NETWORK_LAYOUTS = ("shared", "per_output")


@dataclass(frozen=True)
class DataConfig:
    n_per_action: int = 1000  # |D_a|: points per action that train the network
    n_pred: int = 100  # |D_pred| ⊂ D_a: the GP's points
    n_holdout: int = 2000  # held-out noisy points per action used for calibration
    file: str | None = None  # user data (CSV or NPZ with x, u, x+) instead of simulating


@dataclass(frozen=True)
class ModelConfig:
    kind: str = "s-dkl"
    hidden: tuple[int, ...] = (64, 64)
    # "shared": one network n -> hidden -> n per action (the paper's); "per_output": one network
    # n -> hidden -> 1 per action and output, joined block-diagonally (learning/networks.py:
    # train_networks_per_output), which CROWN bounds far more tightly where outputs need different inputs.
    networks: str = "shared"
    # each network is C x + d + MLP(x): the least-squares linear fit plus an MLP of its residual
    # (learning/networks.py: with_linear_part); CROWN bounds it far more tightly where f is mostly linear
    # (BENCHMARKS.md: sys5d Q^? 66.60 → 37.28 %, Dubins 42.25 → 37.96 % initially). false: the plain MLP.
    linear_part: bool = True
    epochs: int = 200  # network pre-training epochs (stochastic mini-batches)
    batch_size: int = 64
    lr: float = 1e-3
    gp_steps: int = 150  # Adam steps on the exact marginal likelihood
    gp_lr: float = 0.1
    calibrate: bool = True  # held-out variance inflation so that 2σ coverage reaches nominal
    coverage_required: float = 0.93
    pretrained: str | None = None  # a saved model directory (relative to the task file) to start from


@dataclass(frozen=True)
class AbstractionConfig:
    grid_step: tuple[float, ...] | None = None  # defaults to the system's grid step
    truncation: float = 1e-9  # successors whose upper bound is below this are lumped (docs/soundness.md §2)
    # Sub-boxes per dimension on which each cell's network relaxation is also computed, for a tighter
    # output box (hull of theirs ∩ the cell's; bounds/crown.py: relax_network_split). None = one box per
    # cell. Costs prod(relax_split) CROWN passes per cell; refined cells are split the same way.
    relax_split: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.relax_split is not None:
            k = self.relax_split
            if not k or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in k):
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


NO_GUARANTEE_ACTIONS = ("storm", "lowest")
SYNTHESIS_ENGINES = ("certified", "storm")


@dataclass(frozen=True)
class SynthesisConfig:
    threshold: float = 0.95  # Q^yes: p̌ ≥ threshold; Q^no: p̂ < threshold
    # A state counts as having no guarantee below this (the "lowest" rule, the (p̌≈0) column); with engine
    # "storm" also Storm's value-iteration precision.
    precision: float = 1e-6
    # "certified": Storm's strategy at storm_precision, improved until no action improves any product state
    # by more than 1e-10, with certified p̌, p̂ and p* (synthesis/certified.py); "storm": Storm's strategy at
    # `precision`, kept as it is (its p̌, p̂, p* still certified).
    engine: str = "certified"
    storm_precision: float = 1e-3  # Storm's precision for the strategy the "certified" engine starts from
    # Which action the strategy takes where no action guarantees anything (the robust optimum p̌* ≤ precision;
    # synthesis/storm.py: lowest_rows_where_hopeless): "storm" = the action Storm's scheduler returns; "lowest" = the
    # lowest-index action, the rule of the paper's tool (its value iteration keeps the first of tied actions).
    # Changes p̂ there (so Q^no / Q^?), never p̌ by more than the precision.
    no_guarantee_action: str = "storm"


@dataclass(frozen=True)
class RefineConfig:
    rounds: int = 0
    count: int = 200  # cells split per round
    # Bound both halves of every undecided cell and take one Bellman step before choosing (refine.py):
    # on Dubins S-DKL about 0.7 points less Q^? after two rounds, for 20-50 s more per round.
    look_ahead: bool = False


@dataclass(frozen=True)
class UserSystemConfig:
    """A system given by numbers only (no simulator): for a task built from a data file."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    noise_var: tuple[float, ...]
    actions: tuple[str, ...]


@dataclass(frozen=True)
class Task:
    name: str
    system: System
    formula: str
    regions: dict[str, tuple[Box, ...]]
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    abstraction: AbstractionConfig = field(default_factory=AbstractionConfig)
    synthesis: SynthesisConfig = field(default_factory=SynthesisConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    source: str = ""  # the task file it came from
    raw: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def grid_step(self) -> np.ndarray:
        step = self.abstraction.grid_step or self.system.default_grid_step
        if step is None:
            raise ConfigError(f"task '{self.name}': give [abstraction] grid_step (one step per dimension)")
        return np.asarray(step, dtype=np.float64)

    def with_model_kind(self, kind: str) -> Task:
        _check_kind(kind, "--model")
        return dataclasses.replace(self, model=dataclasses.replace(self.model, kind=kind))

    def with_refinement(self, rounds: int | None, count: int | None) -> Task:
        r = dataclasses.replace(
            self.refine,
            rounds=self.refine.rounds if rounds is None else rounds,
            count=self.refine.count if count is None else count,
        )
        return dataclasses.replace(self, refine=r)

    def data_path(self) -> Path | None:
        if self.data.file is None:
            return None
        p = Path(self.data.file)
        return p if p.is_absolute() else Path(self.source).parent / p


# ---------------------------------------------------------------------------------------------------
# Strict loading of dataclasses from TOML tables


def _closest(key: str, known: list[str]) -> str:
    match = difflib.get_close_matches(key, known, n=1)
    return f" (did you mean '{match[0]}'?)" if match else f" (known keys: {', '.join(known)})"


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp)).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and convert lists to tuples."""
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
                return _coerce(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: unexpected value {value!r}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} must be a list, got {type(value).__name__} {value!r}")
        (elem,) = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return tuple(_coerce(v, elem, f"{where}[{i}]") for i, v in enumerate(value))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} must be a number, got {type(value).__name__} {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {type(value).__name__} {value!r}")
        return value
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
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in table:
        if key not in fields:
            raise ConfigError(f"unknown key '{key}' in [{where}]{_closest(key, list(fields))}")
    kwargs = {}
    for name, f in fields.items():
        if name in table:
            kwargs[name] = _coerce(table[name], hints[name], f"'{where}.{name}'")
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"missing required key '{name}' in [{where}]")
    return cls(**kwargs)


# ---------------------------------------------------------------------------------------------------


def _check_kind(kind: str, where: str) -> None:
    if kind not in MODEL_KINDS:
        raise ConfigError(f"{where}: unknown model kind '{kind}'{_closest(kind, list(MODEL_KINDS))}")


def _parse_regions(table: Any, system: System) -> dict[str, tuple[Box, ...]]:
    if not isinstance(table, dict) or not table:
        raise ConfigError("[regions] must be a table mapping each proposition to a list of boxes")
    n = system.dim
    regions: dict[str, tuple[Box, ...]] = {}
    for name, boxes in table.items():
        if not name.isidentifier() or not name.islower():
            raise ConfigError(f"region name '{name}' must be a lower-case identifier (it is an LTLf proposition)")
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
            box = Box(lo, hi)
            X = system.state_space
            if np.any(box.lower < X.lower - 1e-12) or np.any(box.upper > X.upper + 1e-12):
                raise ConfigError(
                    f"{where} = {b} is not inside X = {list(zip(X.lower.tolist(), X.upper.tolist()))}; "
                    "clip it to X"
                )
            out.append(box)
        regions[name] = tuple(out)
    _check_overlaps(regions)
    return regions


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


TOP_KEYS = ["name", "system", "formula", "seed", "regions", "data", "model", "abstraction", "synthesis", "refine"]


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
    for key in raw:
        if key not in TOP_KEYS:
            raise ConfigError(f"{path}: unknown key '{key}'{_closest(key, TOP_KEYS)}")
    for key in ("system", "formula", "regions"):
        if key not in raw:
            raise ConfigError(f"{path}: missing required key '{key}'")
    system = _load_system_entry(raw["system"], path)
    formula = raw["formula"]
    if not isinstance(formula, str) or not formula.strip():
        raise ConfigError(f"{path}: 'formula' must be a non-empty LTLf string such as \"G(!b) & F(a)\"")
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ConfigError(f"{path}: 'seed' must be an integer, got {seed!r}")
    name = raw.get("name", path.stem)
    if not isinstance(name, str):
        raise ConfigError(f"{path}: 'name' must be a string")
    model = build_dataclass(ModelConfig, raw.get("model", {}), "model")
    _check_kind(model.kind, "model.kind")
    data = build_dataclass(DataConfig, raw.get("data", {}), "data")
    if data.n_pred <= 0 or data.n_per_action <= 0:
        raise ConfigError("data.n_per_action and data.n_pred must be positive")
    if data.n_pred > data.n_per_action:
        raise ConfigError(
            f"data.n_pred = {data.n_pred} exceeds data.n_per_action = {data.n_per_action}; D_pred is a subset of D_a"
        )
    if not isinstance(raw["system"], str) and data.file is None:
        raise ConfigError(f"{path}: a system given by numbers needs data.file (there is no simulator)")
    abstraction = build_dataclass(AbstractionConfig, raw.get("abstraction", {}), "abstraction")
    abstraction.relax_pieces(system.dim)  # checks relax_split's length against X's dimension
    synthesis = build_dataclass(SynthesisConfig, raw.get("synthesis", {}), "synthesis")
    if not 0 < synthesis.threshold <= 1:
        raise ConfigError(f"synthesis.threshold must be in (0, 1], got {synthesis.threshold}")
    if not 0 < synthesis.precision < 1:
        raise ConfigError(f"synthesis.precision must be in (0, 1), got {synthesis.precision}")
    if synthesis.engine not in SYNTHESIS_ENGINES:
        raise ConfigError(f"synthesis.engine must be one of {', '.join(map(repr, SYNTHESIS_ENGINES))}, "
                          f"got {synthesis.engine!r}")
    if isinstance(synthesis.storm_precision, bool) or not 0 < synthesis.storm_precision < 1:
        raise ConfigError(f"synthesis.storm_precision must be in (0, 1), got {synthesis.storm_precision}")
    if synthesis.no_guarantee_action not in NO_GUARANTEE_ACTIONS:
        raise ConfigError(f"synthesis.no_guarantee_action must be one of {', '.join(map(repr, NO_GUARANTEE_ACTIONS))}, "
                          f"got {synthesis.no_guarantee_action!r}")
    refine = build_dataclass(RefineConfig, raw.get("refine", {}), "refine")
    if refine.rounds < 0 or refine.count <= 0:
        raise ConfigError("refine.rounds must be ≥ 0 and refine.count > 0")
    task = Task(
        name=name,
        system=system,
        formula=formula,
        regions=_parse_regions(raw["regions"], system),
        seed=seed,
        data=data,
        model=model,
        abstraction=abstraction,
        synthesis=synthesis,
        refine=refine,
        source=str(path),
        raw=raw,
    )
    check_grid(task)
    return task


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
        name=path.stem,
        state_space=Box(np.array(usc.lower), np.array(usc.upper)),
        action_names=usc.actions,
        noise_var=np.array(usc.noise_var),
        dynamics=None,
    )
