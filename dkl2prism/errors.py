"""One base error for everything a user can get wrong.

Every message says what is wrong and how to fix it. The CLI turns a :class:`Dkl2PrismError`
into one line on stderr and exit code 2, with no traceback.
"""

from __future__ import annotations


class Dkl2PrismError(Exception):
    """Base class of all user-facing errors (bad input, missing tool, bad run directory)."""

    exit_code = 2


class ConfigError(Dkl2PrismError):
    """The task file is malformed or inconsistent."""


class DataError(Dkl2PrismError):
    """A data file or data array is unusable."""


class SpecError(Dkl2PrismError):
    """The LTLf formula is malformed or names unknown propositions."""


class ToolError(Dkl2PrismError):
    """An external tool (MONA, Storm) is missing, timed out or failed."""


class ImdpError(Dkl2PrismError):
    """An IMDP (built or read from a file) is malformed or admits no distribution in some row."""


class RunDirError(Dkl2PrismError):
    """A directory is not a (complete, compatible) dkl2prism run directory."""


class ComputeError(Dkl2PrismError):
    """The Dask cluster of [compute] is unreachable, or lost a stage's chunk (its workers kept dying)."""


class CalibrationWarning(UserWarning):
    """The learned model's held-out 2-sigma coverage is below the required level."""
