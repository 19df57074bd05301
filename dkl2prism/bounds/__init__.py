"""Sound bounds: network relaxation (CROWN), posterior mean/variance over boxes, transition intervals.

Modules: crown.py (the network's linear relaxation), artifact.py (PosteriorBounds, the posterior-bounds
stage's artifact), posterior.py (its entry points: action_posterior_bounds, posterior_bounds),
branch_bound.py (branch and bound, its settings BranchAndBound, the thread pool), enclosures.py (the sound
enclosures on sub-boxes, with their proofs), grid1d.py (one-dimensional kernel inputs on a shared grid),
reference.py (the dense reference form of the enclosures), transitions.py (Gaussian interval masses).
"""

from dkl2prism.bounds.artifact import PosteriorBounds
from dkl2prism.bounds.branch_bound import NO_SPLITTING, BranchAndBound
from dkl2prism.bounds.crown import LinearRelaxation, relax_network
from dkl2prism.bounds.posterior import action_posterior_bounds, posterior_bounds
from dkl2prism.bounds.transitions import gaussian_interval_mass

__all__ = [
    "NO_SPLITTING",
    "BranchAndBound",
    "LinearRelaxation",
    "PosteriorBounds",
    "action_posterior_bounds",
    "gaussian_interval_mass",
    "posterior_bounds",
    "relax_network",
]
