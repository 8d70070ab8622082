"""Errors raised by the mapping layer."""

from semslam.core.errors import FormatError, SemslamError


class MappingError(SemslamError):
    """A back-end or map operation failed."""


class GraphFormatError(FormatError):
    """A pose-graph or planar-SLAM text file (g2o, GTSAM) is malformed; the message names the line."""
