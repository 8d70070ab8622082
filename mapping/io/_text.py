"""Shared helpers of the line-oriented text loaders (g2o, GTSAM planar SLAM)."""

from __future__ import annotations

import gzip
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from mapping.errors import GraphFormatError
from semslam.core.types import FloatArray


def read_lines(path: str | Path) -> Iterator[tuple[int, list[str]]]:
    """``(line number, tokens)`` of the non-empty, non-comment lines of a text file."""
    p = Path(path)
    try:
        raw = gzip.decompress(p.read_bytes()) if p.suffix == ".gz" else p.read_bytes()
    except FileNotFoundError:
        raise GraphFormatError(f"{p}: no such file") from None
    except (OSError, EOFError) as err:
        raise GraphFormatError(f"{p}: cannot read: {err}") from err
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise GraphFormatError(f"{p}: not a text file ({err})") from err
    for number, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if tokens and not tokens[0].startswith("#"):
            yield number, tokens


def numbers(
    path: str | Path, number: int, tokens: list[str], n_ints: int, n_floats: int
) -> tuple[list[int], FloatArray]:
    """Parse ``tag int*n_ints float*n_floats`` (extra trailing tokens are an error)."""
    want = 1 + n_ints + n_floats
    if len(tokens) != want:
        raise GraphFormatError(
            f"{path}:{number}: {tokens[0]} needs {want - 1} fields, got {len(tokens) - 1}"
        )
    try:
        ints = [int(t) for t in tokens[1 : 1 + n_ints]]
        floats = np.array([float(t) for t in tokens[1 + n_ints :]], dtype=np.float64)
    except ValueError as err:
        raise GraphFormatError(f"{path}:{number}: {tokens[0]}: bad number ({err})") from None
    if any(i < 0 for i in ints):
        raise GraphFormatError(f"{path}:{number}: {tokens[0]}: negative id")
    if not np.all(np.isfinite(floats)):
        raise GraphFormatError(f"{path}:{number}: {tokens[0]}: NaN or inf")
    return ints, floats


def symmetric(upper: FloatArray, n: int) -> FloatArray:
    """An ``n x n`` symmetric matrix from its row-major upper triangle."""
    m = np.zeros((n, n))
    m[np.triu_indices(n)] = upper
    return m + np.triu(m, 1).T


def check_pd(path: str | Path, number: int, matrix: FloatArray, what: str) -> None:
    try:
        np.linalg.cholesky(matrix)
    except np.linalg.LinAlgError:
        raise GraphFormatError(
            f"{path}:{number}: {what} is not positive definite: {matrix.tolist()}"
        ) from None


def wrap_scalar(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi
