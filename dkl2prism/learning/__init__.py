"""Learning: GP, NN-GP, F-DKL and S-DKL (and their limited variants), calibrated on held-out data."""

from dkl2prism.learning.accuracy import accuracy_report, format_accuracy_table, run_accuracy
from dkl2prism.learning.calibration import CalibrationRecord
from dkl2prism.learning.model import LearnedModel, load_model, train_model
from dkl2prism.learning.posterior import ActionPosterior, DimPosterior, network_forward

__all__ = [
    "ActionPosterior",
    "CalibrationRecord",
    "DimPosterior",
    "LearnedModel",
    "accuracy_report",
    "format_accuracy_table",
    "load_model",
    "network_forward",
    "run_accuracy",
    "train_model",
]
