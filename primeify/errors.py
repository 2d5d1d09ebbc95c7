"""Named errors. Each message says what was wrong, what was found instead, and what to do.

The command line reports a named error in one line (exit 2 where it derives from ValueError, TypeError,
FileNotFoundError or FileExistsError: bad input; else exit 1: a runtime failure) and shows the traceback of
anything else, a bug. A named error also derives from the builtin a caller of the Python API would expect.
"""

from __future__ import annotations

__all__ = [
    "PrimeifyError",
    "InputError",
    "InputNotFoundError",
    "RunExistsError",
    "MissingPackageError",
    "DeviceError",
    "DataReadError",
    "AlreadyWrappedError",
    "NotWrappedError",
    "TargetNotFoundError",
    "UnsupportedModuleError",
    "BackboneMismatchError",
    "NonFiniteInputError",
    "UninitializedWeightsError",
    "ArtifactError",
    "TeacherError",
    "WeightsError",
    "CheckpointError",
    "NoBuiltinModelError",
    "MergingError",
]


class PrimeifyError(Exception):
    """Base class of every error primeify raises on purpose."""


class InputError(PrimeifyError, ValueError):
    """Bad input from the caller: an argument, a setting or data that cannot work as given."""


class InputNotFoundError(PrimeifyError, FileNotFoundError):
    """A path the caller named does not exist, or does not hold what it must (a run to resume, a teacher)."""


class RunExistsError(PrimeifyError, FileExistsError):
    """An output folder already holds a run, and neither resuming nor replacing it was asked for."""


class MissingPackageError(PrimeifyError, ImportError):
    """A package that the asked-for feature needs is not installed."""


class DeviceError(PrimeifyError, RuntimeError):
    """The device asked for is not available on this machine."""


class DataReadError(PrimeifyError, RuntimeError):
    """Data files that passed the checks fail to decode when read (damaged after the check, or only partly readable)."""


class AlreadyWrappedError(PrimeifyError):
    """The model already holds PrimeAttention layers."""


class NotWrappedError(PrimeifyError):
    """An operation that needs a wrapped model got a plain one."""


class TargetNotFoundError(PrimeifyError, KeyError):
    """A target module path does not exist in the model."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


class UnsupportedModuleError(PrimeifyError, TypeError):
    """A target exists but is not an attention module of a supported shape."""


class BackboneMismatchError(PrimeifyError, ValueError):
    """The model is not of the backbone that was named, or of none that is known."""


class NonFiniteInputError(PrimeifyError, ValueError):
    """NaN or Inf reached a routed layer, where it would make every routing decision meaningless."""


class UninitializedWeightsError(PrimeifyError, ValueError):
    """The model's weights were never loaded (e.g. NaN buffers of a freshly constructed VGGT-Omega)."""


class ArtifactError(PrimeifyError, ValueError):
    """A saved artifact is missing, corrupt, or does not match the model."""


class TeacherError(PrimeifyError, ValueError):
    """A trained teacher's card or weights file is missing, damaged, or does not match the other."""


class WeightsError(PrimeifyError, ValueError):
    """A ``--weights`` file cannot be read: truncated, damaged, or not a checkpoint at all."""


class CheckpointError(PrimeifyError, ValueError):
    """A training checkpoint is incomplete or damaged."""


class NoBuiltinModelError(PrimeifyError, ValueError):
    """The backbone has no architecture primeify can build (``generic``): the model must come from the caller."""


class MergingError(PrimeifyError, ValueError):
    """Token merging cannot be set up, undone or run as asked (merged already, not merged, a ratio it cannot meet)."""
