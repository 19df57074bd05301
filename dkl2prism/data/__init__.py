"""Data: samples (x, u, x+) simulated from a benchmark or read from a user's file, validated."""

from dkl2prism.data.dataset import Dataset, load_data_file, simulate, split_for_task

__all__ = ["Dataset", "load_data_file", "simulate", "split_for_task"]
