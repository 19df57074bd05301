"""The IMDP abstraction of a learned model over a partition (paper §IV; docs/soundness.md §1-2)."""

from dkl2prism.abstraction.builder import (
    LUMP_EPSILON,
    OUTSIDE,
    TRUNCATED,
    Abstraction,
    AbstractionReport,
    RowBlock,
    assemble_imdp,
    build_abstraction,
    build_rows,
    merge_blocks,
    rebuild_after_split,
    rows_of_imdp,
)

__all__ = [
    "LUMP_EPSILON",
    "OUTSIDE",
    "TRUNCATED",
    "Abstraction",
    "AbstractionReport",
    "RowBlock",
    "assemble_imdp",
    "build_abstraction",
    "build_rows",
    "merge_blocks",
    "rebuild_after_split",
    "rows_of_imdp",
]
