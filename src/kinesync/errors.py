"""Exceptions raised for bad input; each message names the file (when known) and the problem."""

from __future__ import annotations


class KinesyncError(Exception):
    """Base class of every error kinesync raises on purpose."""


class StudyError(KinesyncError):
    """A study folder, its ``study.yaml``, ``trials.tsv`` or a CSV in it is malformed or inconsistent."""


class ConfigError(KinesyncError):
    """The workflow configuration fails its schema or a cross-check."""


class VideoError(KinesyncError):
    """A video cannot be opened or decoded, is empty, or changes size mid-stream."""


class TrackError(KinesyncError):
    """2D tracking or labelling failed (markers not found, lost too long, all missing)."""


class CalibrationError(KinesyncError):
    """Too few or degenerate control points, or a calibration that cannot be solved."""


class SyncError(KinesyncError):
    """The clock offset between cameras cannot be estimated from the data."""
