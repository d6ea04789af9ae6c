"""Estimation stages as pure functions over arrays: state, accel, wrench, momentum, locate, track."""

from virtualskin.pipeline.estimate import estimate as estimate  # the Python API: vskin estimate

__all__ = ["estimate"]
