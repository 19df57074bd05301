"""The interval MDP artifact and its file formats (Storm DRN, PRISM explicit)."""

from dkl2prism.imdp.model import IMDP, SINK_ACTION

__all__ = ["IMDP", "SINK_ACTION"]
