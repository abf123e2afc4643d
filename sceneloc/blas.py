"""numpy's and OpenCV's BLAS on one thread while a query runs (threadpoolctl).

Both bundle OpenBLAS, whose worker threads keep spinning for a while after each call. On a 2-core CPU they take
the cores from torch's threads: after the keyframe step's numpy products the next query's network took 22 ms
(encoder) + 15 ms (head) instead of 11 + 7, and a whole query 70 ms instead of 46 (5-minute model, default
room, 80 test frames, ``OPENBLAS_NUM_THREADS=1`` against unset). The products a query makes are small, so one
thread loses nothing. torch's own pool (OpenMP) is left alone.
"""
from __future__ import annotations

import functools


@functools.lru_cache(maxsize=1)
def _openblas():
    import cv2  # noqa: F401 - loaded first, so that the controller sees OpenCV's copy of OpenBLAS too
    import numpy  # noqa: F401
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController().select(internal_api="openblas")


def one_blas_thread():
    """A context manager: OpenBLAS (every copy loaded) on one thread inside, as before outside (about 30 us)."""
    return _openblas().limit(limits=1)
