"""Sound bounds: network relaxation (CROWN), posterior mean/variance over boxes, transition intervals."""

from dkl2prism.bounds.crown import LinearRelaxation, relax_network
from dkl2prism.bounds.kernel import (
    NO_SPLITTING,
    BranchAndBound,
    PosteriorBoxBounds,
    action_posterior_bounds,
    posterior_bounds,
)
from dkl2prism.bounds.transitions import gaussian_interval_mass

__all__ = [
    "NO_SPLITTING",
    "BranchAndBound",
    "LinearRelaxation",
    "PosteriorBoxBounds",
    "action_posterior_bounds",
    "gaussian_interval_mass",
    "posterior_bounds",
    "relax_network",
]
