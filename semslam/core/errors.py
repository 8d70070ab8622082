"""The error hierarchy: every semslam error derives from :class:`SemslamError`.

Each layer has its own subclasses (``perception.errors``, ``mapping.errors``,
``datasets_synthetic.errors``); errors are translated at layer boundaries with
``raise XError(msg) from err``. The CLI turns a ``SemslamError`` into one line
on stderr and a non-zero exit status.
"""

from __future__ import annotations


class SemslamError(Exception):
    """Base of every error semslam raises on purpose."""

    #: exit status the CLI uses for this error (1: bad data, 2: bad usage)
    exit_status: int = 1


class UsageError(SemslamError):
    """The caller asked for something that cannot be done as asked."""

    exit_status = 2


class ShapeError(SemslamError, ValueError):
    """An array has the wrong shape or dtype; the message names both."""


class ConfigError(UsageError):
    """A configuration file or value is invalid."""


class FormatError(SemslamError):
    """A file on disk is missing, truncated or malformed."""


class RunFormatError(FormatError):
    """A run folder (``run.json`` and its streams) is invalid."""


class MapFormatError(FormatError):
    """A map bundle is invalid."""
