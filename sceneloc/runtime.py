"""The machine as this process sees it: cores, threads (torch's and numpy's/OpenCV's BLAS), device and bf16.

torch is imported inside the functions that need it: ``import sceneloc`` and the stages that need no network
(synth, map, info) stay free of its import time.
"""
from __future__ import annotations

import functools
import os
import platform
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sceneloc import __version__
from sceneloc.errors import InputError

if TYPE_CHECKING:
    import torch


def numpy_without_hugepages() -> bool:
    """Stop numpy from asking for transparent huge pages for its large arrays (process-wide); False where the
    user set ``NUMPY_MADVISE_HUGEPAGE`` (their choice stands) or this numpy has no switch.

    On the 2-core VM behind our figures, a fresh 2 MB huge page cost tens of milliseconds to fault in: a 1.3M-cell
    buffer's targets took 3.5 s instead of 0.2, and a 1.5-minute build made 8214 steps instead of 5682, 7/8
    held-out views right with the network alone instead of 5/8 (docs/experiments/2026-12-18_numpy-hugepages.md).
    """
    if os.environ.get("NUMPY_MADVISE_HUGEPAGE"):
        return False
    switch = getattr(np._core.multiarray, "_set_madvise_hugepage", None)  # numpy >= 2 (pyproject); private
    if switch is None:
        return False
    switch(False)
    return True


def cpu_threads() -> int:
    """CPU cores this process may run on (its affinity, not the machine's count), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def split_cores() -> tuple[set[int], set[int]] | None:
    """(main cores, side core): the last usable core for side work and the rest; None with one core."""
    try:
        cores = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    return (set(cores[:-1]), {cores[-1]}) if len(cores) >= 2 else None


@contextmanager
def pinned(cores: set[int] | None) -> Iterator[None]:
    """Run the block on ``cores`` only (None: unchanged), then restore the affinity."""
    if not cores:
        yield
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cores)
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def pick_device(device: str = "auto") -> torch.device:
    """``auto``: CUDA where there is a device, else the CPU; ``cuda`` without one is an input error."""
    import torch

    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is available (use --device auto or cpu)")
    return torch.device(device)


@functools.lru_cache(maxsize=1)
def cpu_has_fast_bf16() -> bool:
    """Whether this CPU computes in bf16 natively (AMX or AVX-512 BF16).

    bf16 is used only where it pays: with AMX it runs the encoder several times faster than fp32, on an AVX-512
    CPU without BF16 several times slower (docs/experiments/2026-12-16_cpu-without-bf16.md).
    """
    import torch

    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):  # private in torch 2.x, hence getattr
        fn = getattr(torch.cpu, probe, None)
        try:
            if fn is not None and fn():
                return True
        except Exception:  # noqa: BLE001 - a probe that fails just means "not known to be fast"
            pass
    return False


def autocast(device: torch.device, enabled: bool = True):
    """Mixed precision where it is faster: fp16 on CUDA, bf16 on CPUs with native bf16, else fp32."""
    import torch

    if device.type == "cpu":
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled and cpu_has_fast_bf16())
    return torch.autocast(device.type, dtype=torch.float16, enabled=enabled)


# numpy and OpenCV each bundle OpenBLAS, whose worker threads keep spinning for a while after each call; on 2
# cores they took the cores from torch's threads and doubled a query's network time
# (docs/experiments/2026-12-18_one-blas-thread.md). A query's products are small, so one thread loses nothing;
# torch's own pool (OpenMP) is left alone.
@functools.lru_cache(maxsize=1)
def _openblas():
    import cv2  # noqa: F401 - loaded first, so that the controller sees OpenCV's copy of OpenBLAS too
    import numpy  # noqa: F401
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController().select(internal_api="openblas")


class _OneBlasThread:
    """The process-wide OpenBLAS limit shared by every thread inside :func:`one_blas_thread`: the first to enter
    sets it, the last to leave restores what was there before. A limit per ``with`` would not do with several
    threads: their enter/exit pairs interleave, and one that restores while another is inside (or restores the
    limit another set) leaves BLAS on one thread for good, or on all of them mid-query."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._inside = 0
        self._limiter = None

    def __enter__(self) -> None:
        with self._lock:
            if self._inside == 0:
                self._limiter = _openblas().limit(limits=1)
            self._inside += 1

    def __exit__(self, *exc) -> None:
        with self._lock:
            self._inside -= 1
            if self._inside == 0:
                self._limiter.restore_original_limits()
                self._limiter = None


_ONE_BLAS_THREAD = _OneBlasThread()


def one_blas_thread() -> _OneBlasThread:
    """A context manager: OpenBLAS (every copy loaded) on one thread inside, as before once no thread is inside
    (about 30 us); safe with several threads at once (a service's workers)."""
    return _ONE_BLAS_THREAD


def environment(device: str) -> dict:
    """Versions, CPU, device and bf16 support: what every benchmark result records beside its figures."""
    import cv2
    import kornia
    import pycolmap
    import torch

    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    dev = pick_device(device)
    return {
        "sceneloc": __version__, "python": platform.python_version(), "platform": platform.platform(),
        "torch": torch.__version__, "pycolmap": pycolmap.__version__, "opencv": cv2.__version__,
        "kornia": kornia.__version__, "numpy": np.__version__, "device": str(dev),
        "gpu": torch.cuda.get_device_name(0) if dev.type == "cuda" else None,
        "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(), "cpu": cpu,
        # training speed differs ~5x between CPUs with and without native bf16 (docs/results.md)
        "cpu_fast_bf16": cpu_has_fast_bf16(),
    }
