"""The error family of virtualskin: one root, one subclass per package."""

from __future__ import annotations


class VirtualSkinError(Exception):
    """Root of every error virtualskin raises for bad input or impossible requests."""


class ModelError(VirtualSkinError):
    """A robot description or config is wrong or inconsistent (models/)."""


class DataError(VirtualSkinError):
    """A log or dataset cannot be read, converted or trusted (data/)."""


class SimulationError(VirtualSkinError):
    """A simulated experiment cannot be set up or run (data/sim/)."""


class PipelineError(VirtualSkinError):
    """An estimation stage cannot run on its inputs (pipeline/)."""


class ReportError(VirtualSkinError):
    """A figure or report cannot be produced (reports/)."""
