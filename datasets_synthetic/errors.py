"""Errors raised by the simulators."""

from semslam.core.errors import FormatError, SemslamError


class SimulationError(SemslamError):
    """A simulation could not be set up or run."""


class WorldFormatError(FormatError):
    """A world file is missing or malformed."""
