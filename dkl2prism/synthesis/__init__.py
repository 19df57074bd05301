"""Synthesis: robust strategy and the bounds p̌, p̂ with Storm; a numpy reference value iteration for tests."""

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
