"""Writing files so that a reader never sees half of one (a temporary file beside it, then rename), and the
torch payload files (models, encoders) that are read with ``weights_only=True``.

torch is imported inside the payload functions: writing a map or a report needs none.
"""
from __future__ import annotations

import io
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from sceneloc.errors import InputError


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary path beside ``path``; renamed onto it if the block succeeds, removed if it fails.

    ``suffix`` matters to writers that pick a format by extension (numpy's .npz, for instance).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes files private; outputs are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def write_payload(path: str | Path, payload: dict) -> None:
    """torch.save a payload of tensors and plain data atomically (temporary file, then rename)."""
    import torch

    buf = io.BytesIO()
    torch.save(payload, buf)
    write_bytes_atomic(Path(path), buf.getvalue())


def load_payload(path: str | Path, fmt: str, kind: str, missing: str) -> dict:
    """A payload dict with header ``fmt``, loaded with ``weights_only=True`` (a file that would run code is
    refused); ``kind`` names the file in errors, ``missing`` is the error for an absent file."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: {missing}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means "not such a file"
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"{path}: not a sceneloc {kind} file (refused to load: {first[:160]})") from None
    if not isinstance(payload, dict) or payload.get("format") != fmt:
        raise InputError(f"{path}: not a sceneloc {kind} file (no '{fmt}' header)")
    return payload


def plain(x):
    """Metadata as plain Python types only (what weights_only loading accepts)."""
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, str):  # str subclasses (torch.__version__) are refused by weights_only loading
        return str(x)
    return x


def atomic_torch_save(obj, path: Path) -> None:
    """torch.save straight to a temporary file beside ``path``, then rename (training checkpoints)."""
    import torch

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
