"""Errors raised by the perception layer."""

from semslam.core.errors import SemslamError


class PerceptionError(SemslamError):
    """A front-end could not process its input."""
