"""Refinement (paper §IV): which undecided cells to split, and along which dimension (ranking.py), with an
optional look-ahead that bounds the halves and takes one Bellman step (lookahead.py). The refined round
itself runs as every round does (rounds.py), from the plan :func:`refine_partition` returns."""

from dkl2prism.refinement.lookahead import ChildModel, one_step_values, split_outlook
from dkl2prism.refinement.ranking import (
    beta_scores,
    choose_split_dims,
    locally_decidable,
    priority,
    refine_partition,
    relaxation_split_dims,
    scores,
    value_change,
)

__all__ = [
    "ChildModel",
    "beta_scores",
    "choose_split_dims",
    "locally_decidable",
    "one_step_values",
    "priority",
    "refine_partition",
    "relaxation_split_dims",
    "scores",
    "split_outlook",
    "value_change",
]
