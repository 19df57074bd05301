"""Partitions of X into boxes (a grid, later refined), labelled by the regions, with point location."""

from dkl2prism.partition.partition import Partition, grid_partition

__all__ = ["Partition", "grid_partition"]
