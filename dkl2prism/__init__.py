"""dkl2prism: from data to a controller with formal guarantees.

Stages (one subpackage each; ``stage.py`` is the protocol they share, ``rounds.py`` one round of them,
``runner.py`` the driver, docs/architecture.md the overview):
    systems, data   the problem: dynamics, noise, X, samples (x, u, x+)
    learning        GP / NN-GP / F-DKL / S-DKL models (+ limited variants), calibration
    partition       grid and refined partitions of X, point location
    bounds          CROWN relaxation, posterior mean/variance bounds, Gaussian transition intervals
    abstraction     the IMDP over the partition
    imdp            the IMDP artifact and its files (Storm DRN, PRISM explicit)
    spec            LTLf → DFA (MONA), product IMDP × DFA
    synthesis       Storm robust strategy, lower/upper satisfaction probabilities
    strategy        Controller: continuous state → action, tracking the DFA
    refinement      which cells to split next (ranking, look-ahead)
    summary, validate, plots, io, export, cli

Public verbs: ``load_task``, ``run_task``, ``load_run``; artifacts: ``Task`` (a ``Problem`` and the ``Method``
that solves it), ``Run``, ``Controller``;
``NO_ACTION`` (-1), what ``Controller.act`` returns where the strategy has no action (the run is decided, or
was reached only through the ``truncated`` lump, where nothing is guaranteed).
"""

from __future__ import annotations

__version__ = "0.1.0"

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from dkl2prism.config import Method, Problem, Task, load_task
    from dkl2prism.runner import Run, load_run, run_task
    from dkl2prism.strategy import NO_ACTION, Controller

__all__ = ["NO_ACTION", "Controller", "Method", "Problem", "Run", "Task", "__version__", "load_run", "load_task",
           "run_task"]


def __getattr__(name: str) -> Any:  # lazy: `import dkl2prism` stays cheap (no torch, no stormpy)
    if name in ("Method", "Problem", "Task", "load_task"):
        from dkl2prism import config

        return getattr(config, name)
    if name in ("Run", "load_run", "run_task"):
        from dkl2prism import runner

        return getattr(runner, name)
    if name in ("Controller", "NO_ACTION"):
        from dkl2prism import strategy

        return getattr(strategy, name)
    raise AttributeError(f"module 'dkl2prism' has no attribute {name!r}")
