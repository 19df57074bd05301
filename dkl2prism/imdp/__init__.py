"""The interval MDP artifact and its file formats (Storm DRN, PRISM explicit)."""

from dkl2prism.imdp.drn import read_drn, write_drn
from dkl2prism.imdp.model import IMDP, SINK_ACTION
from dkl2prism.imdp.prism import read_prism, write_prism

__all__ = ["IMDP", "SINK_ACTION", "read_drn", "read_prism", "write_drn", "write_prism"]
