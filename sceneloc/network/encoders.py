"""Which encoder a model uses: learned per scene, the shipped pretrained one, or a fixed random one.

- ``scratch``: the encoder is trained end to end for the scene, then frozen for head-only training.
- ``pretrained``: the encoder shipped in ``sceneloc/weights/`` (trained once on many synthetic scenes by
  ``scripts/pretrain_encoder.py``) is frozen; only the head is trained, on a feature buffer. A model file
  then stores just the head and the hash of the encoder it needs.
- ``finetune``: starts from the pretrained encoder, then trains like ``scratch`` (end to end, then head
  only); the model file stores the whole network.
- ``random``: a frozen randomly initialised encoder whose BatchNorm statistics are fitted to the scene's
  images; the baseline that shows what pretraining buys.
"""
from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import numpy as np
import torch

from sceneloc.errors import InputError
from sceneloc.files import load_payload, plain, write_payload
from sceneloc.network.model import Encoder, encoder_arch, normalise_gray

FROM_PRETRAINED = ("pretrained", "finetune")  # encoders that start from the shipped weights
FROZEN = ("pretrained", "random")  # encoders that are never trained: the whole budget goes to the head

ENCODERS = ("pretrained", "finetune", "scratch", "random")
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
PRETRAINED_FILE = WEIGHTS_DIR / "encoder_v1.pt"
ENCODER_FORMAT = "sceneloc-encoder"


def state_hash(state: dict[str, torch.Tensor]) -> str:
    """A short content hash of a state dict (names, shapes and fp16 values), independent of the file."""
    h = hashlib.sha256()
    for k in sorted(state):
        v = state[k]
        h.update(k.encode())
        h.update(str(tuple(v.shape)).encode())
        h.update((v.half() if v.is_floating_point() else v).cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def save_encoder(path: str | Path, encoder: Encoder, meta: dict) -> str:
    """Write encoder weights (fp16) with their hash and plain metadata; returns the hash."""
    state = {k: (v.half() if v.is_floating_point() else v).cpu() for k, v in encoder.state_dict().items()}
    digest = state_hash(state)
    write_payload(path, {"format": ENCODER_FORMAT, "version": 1, "hash": digest, "meta": plain(meta),
                         "state_dict": state})
    return digest


def read_encoder_file(path: str | Path) -> dict:
    """An encoder file's payload, loaded with ``weights_only=True`` and checked against its hash."""
    payload = load_payload(path, ENCODER_FORMAT, "encoder",
                           "no pretrained encoder file (reinstall sceneloc or use --encoder scratch)")
    if state_hash(payload["state_dict"]) != payload.get("hash"):
        raise InputError(f"{path}: encoder weights do not match their hash (damaged file)")
    return payload


@functools.lru_cache(maxsize=4)
def _pretrained_payload(path: str) -> dict:
    return read_encoder_file(path)


def pretrained_encoder(path: str | Path | None = None) -> tuple[Encoder, str, dict]:
    """The shipped encoder (frozen, eval mode), its hash and its metadata; ``path`` names another encoder file
    (``TrainConfig.encoder_file``, to evaluate one being pretrained)."""
    payload = _pretrained_payload(str(path or PRETRAINED_FILE))
    enc = Encoder.from_arch(encoder_arch(payload["meta"]))
    enc.load_state_dict({k: v.float() for k, v in payload["state_dict"].items()})
    for p in enc.parameters():
        p.requires_grad_(False)
    return enc.eval(), payload["hash"], payload["meta"]


@torch.no_grad()
def fit_batchnorm(encoder: Encoder, images: list[np.ndarray], device: torch.device, n: int = 64, seed: int = 0) -> None:
    """Set every BatchNorm's running statistics to the mean and variance over ``n`` of the images."""
    rng = np.random.default_rng(seed)
    for m in encoder.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.reset_running_stats()
            m.momentum = None  # cumulative average over the calls
    encoder.train()
    for i in rng.choice(len(images), size=min(n, len(images)), replace=False):
        x = torch.from_numpy(normalise_gray(images[i]))[None, None].to(device)
        encoder(x)
    encoder.eval()
