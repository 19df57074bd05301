"""Synthesis: Storm's robust strategy, improved and certified (p̌, p̂, p*) by certified.py on bellman.py's sound
row bounds; a numpy reference value iteration for tests."""

from dkl2prism.synthesis.storm import (
    SynthesisResult,
    SynthesisTimings,
    check_imdp,
    evaluate_strategy,
    lump_zero_lower_bounds,
    synthesize,
)

__all__ = [
    "SynthesisResult",
    "SynthesisTimings",
    "check_imdp",
    "evaluate_strategy",
    "lump_zero_lower_bounds",
    "synthesize",
]
