"""Systems: the problem side (dynamics, noise, safe set X, actions). Methods live elsewhere."""

from dkl2prism.systems.system import Box, System, load_system

__all__ = ["Box", "System", "load_system"]
