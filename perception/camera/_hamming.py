"""Compiled brute-force Hamming matching of binary descriptors (numba, ``nopython``,
cached on disk).

Internal module of :mod:`perception.camera.orb`. One pass over every (query, train) pair
gives what the ratio test and the mutual check need: each query's best and second-best
distance and best train index, and each train descriptor's best query. It replaced a
forward ``cv2.batchDistance(K=2)`` plus a backward ``batchDistance(K=1)`` over candidate
queries, which computed most pair distances twice. Ties resolve as ``batchDistance``
does (the lowest index wins a tie for best; a distance equal to the best becomes the
second), so the matches are the same.
"""

from __future__ import annotations

import numba
import numpy as np

from semslam.core.types import IntArray

_M1 = np.uint64(0x5555555555555555)
_M2 = np.uint64(0x3333333333333333)
_M4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_H01 = np.uint64(0x0101010101010101)
_S1, _S2, _S4, _S56 = np.uint64(1), np.uint64(2), np.uint64(4), np.uint64(56)
#: larger than any Hamming distance of a descriptor of at most 2**27 bytes
_FAR = 1 << 30


@numba.njit(cache=True, nogil=True, inline="always")
def _popcount(x: np.uint64) -> np.uint64:
    # the bit-parallel count; LLVM turns this idiom into the CPU's popcnt instruction
    x = x - ((x >> _S1) & _M1)
    x = (x & _M2) + ((x >> _S2) & _M2)
    x = (x + (x >> _S4)) & _M4
    return (x * _H01) >> _S56


@numba.njit(cache=True, nogil=True)
def knn2_and_back(
    query: np.ndarray, train: np.ndarray
) -> tuple[IntArray, IntArray, IntArray, IntArray]:
    """Descriptors as ``(N, W)`` and ``(M, W)`` uint64 words: ``(best, second, best_train,
    back)``: per query its two smallest distances and the train index of the smallest
    (second is ``_FAR`` when ``M < 2``), per train descriptor the query index nearest it.

    Each query's distances to every train descriptor are computed first into one row (a
    loop without branches, which LLVM vectorises; ORB's 4 words unrolled), then scanned:
    about 25 % less time than the scan inside the distance loop."""
    n, m, w = query.shape[0], train.shape[0], query.shape[1]
    best = np.empty(n, np.int64)
    second = np.empty(n, np.int64)
    best_train = np.empty(n, np.int64)
    col = np.full(m, _FAR, np.int64)
    back = np.zeros(m, np.int64)
    row = np.empty(m, np.int64)
    for i in range(n):
        if w == 4:
            q0, q1, q2, q3 = query[i, 0], query[i, 1], query[i, 2], query[i, 3]
            for j in range(m):
                # unsigned throughout: int64 + uint64 is float64 in numba
                row[j] = np.int64(
                    _popcount(q0 ^ train[j, 0])
                    + _popcount(q1 ^ train[j, 1])
                    + _popcount(q2 ^ train[j, 2])
                    + _popcount(q3 ^ train[j, 3])
                )
        else:
            for j in range(m):
                bits = np.uint64(0)
                for k in range(w):
                    bits += _popcount(query[i, k] ^ train[j, k])
                row[j] = np.int64(bits)
        b1, b2, bj = np.int64(_FAR), np.int64(_FAR), 0
        for j in range(m):
            d = row[j]
            if d < b1:
                b2, b1, bj = b1, d, j
            elif d < b2:
                b2 = d
            if d < col[j]:
                col[j] = d
                back[j] = i
        best[i], second[i], best_train[i] = b1, b2, bj
    return best, second, best_train, back
