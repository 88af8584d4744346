"""Errors of calib_ros: one base class, one subclass per kind of failure.

Every message names the bad value and what to do about it. The command line turns
:class:`CalibError` into ``error: <message>`` on stderr and an exit code: 1 for bad
input (:class:`InputError` and its subclasses), 2 for a refusal
(:class:`RefusedError`: the data were read but the result is not trustworthy).
"""

from __future__ import annotations


class CalibError(Exception):
    """Base class of every error calib_ros raises on purpose."""

    exit_code: int = 1


class InputError(CalibError):
    """The input (file, message, option) is unusable as given."""


class BagError(InputError):
    """A bag is missing, unreadable, or lacks the requested topics."""


class ImageFormatError(InputError):
    """An image message cannot be turned into an array (encoding, sizes)."""


class CalibrationFileError(InputError):
    """A calibration YAML/JSON file is malformed."""


class SessionError(InputError):
    """A saved session cannot be loaded or does not match the request."""


class RefusedError(CalibError):
    """The data were usable but the result fails a quality check."""

    exit_code = 2


class NotEnoughViewsError(RefusedError):
    """Too few views (or points) to determine the requested parameters."""


class NotEnoughPointsError(NotEnoughViewsError):
    """Too few usable points (e.g. fewer than 3 for a rigid-body pose)."""


class NotEnoughSamplesError(NotEnoughViewsError):
    """Too few stamped samples in a time window to estimate derivatives."""


class DegenerateGeometryError(RefusedError):
    """The geometry cannot determine the parameters (e.g. fronto-parallel views)."""


class QualityGateError(RefusedError):
    """A calibration was computed but fails the quality gate.

    Attributes:
        reasons: one human sentence per failed criterion, with the remedy.
        measures: the measured values the gate looked at.
        result: the calibration that was refused (for reports and diagnosis).
    """

    def __init__(self, message: str, *, reasons: tuple[str, ...] = (),
                 measures: dict[str, float] | None = None, result: object = None) -> None:
        super().__init__(message)
        self.reasons = reasons
        self.measures = dict(measures or {})
        self.result = result  # the refused calibration, for reports; never to be used


class SolverError(RefusedError):
    """A numerical solver failed to converge or produced non-finite values."""


__all__ = [
    "BagError",
    "CalibError",
    "CalibrationFileError",
    "DegenerateGeometryError",
    "ImageFormatError",
    "InputError",
    "NotEnoughPointsError",
    "NotEnoughSamplesError",
    "NotEnoughViewsError",
    "QualityGateError",
    "RefusedError",
    "SessionError",
    "SolverError",
]
