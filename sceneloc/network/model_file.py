"""The model file (docs/formats/model_file.md): the network's weights, its metadata and its keyframes.

Written atomically, read with ``weights_only=True``: a file that would run code is refused.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from sceneloc.errors import InputError
from sceneloc.files import load_payload, plain, write_payload
from sceneloc.network import int8
from sceneloc.network.encoders import pretrained_encoder
from sceneloc.network.keyframes import Keyframes
from sceneloc.network.model import SceneCoordNet, arch_kwargs, fuse_conv_bn

FORMAT = "sceneloc-model"
FORMAT_VERSION = 1


@dataclass
class SceneModel:
    """A loaded model file (:func:`load_model`): the network, its plain metadata and its keyframes."""

    net: SceneCoordNet
    meta: dict = field(default_factory=dict)
    keyframes: Keyframes | None = None  # None in files without them
    _inference_net: SceneCoordNet | None = field(default=None, repr=False)
    _int8_encoder: nn.Module | None = field(default=None, repr=False)

    @property
    def inference_net(self) -> SceneCoordNet:
        """``net`` with BatchNorm folded into the convolutions (:func:`fuse_conv_bn`), built once."""
        if self._inference_net is None:
            self._inference_net = fuse_conv_bn(self.net)
        return self._inference_net

    @property
    def int8_encoder(self) -> nn.Module:
        """The encoder in int8 for CPU queries (:mod:`sceneloc.network.int8`), built once; ValueError without a record."""
        if self._int8_encoder is None:
            if not self.meta.get("int8"):
                raise ValueError("the model file has no int8 calibration")
            self._int8_encoder = int8.quantized_encoder(self.inference_net.encoder, self.meta["int8"])
        return self._int8_encoder

    @property
    def train_size(self) -> tuple[int, int]:
        return tuple(self.meta["train_size"])  # (width, height) of the network input

    @property
    def K(self) -> np.ndarray:
        return np.asarray(self.meta["K"], dtype=np.float64)  # intrinsics at train_size


def save_model(path: str | Path, net: SceneCoordNet, meta: dict, fp16: bool = True, keyframes=None) -> int:
    """Write the model atomically (temporary file, then rename). Returns the file size in bytes.

    ``keyframes`` (:class:`~sceneloc.network.keyframes.Keyframes`) go into the file too, for precise queries."""
    path = Path(path)
    head_only = meta.get("arch", {}).get("encoder") == "pretrained"  # the package ships the encoder
    state = {k: (v.half() if fp16 and v.is_floating_point() and k not in ("center", "scale") else v).cpu()
             for k, v in net.state_dict().items() if not (head_only and k.startswith("encoder."))}
    payload = {"format": FORMAT, "version": FORMAT_VERSION, "meta": plain(meta), "state_dict": state}
    if keyframes is not None:
        payload["keyframes"] = keyframes.to_payload()
    write_payload(path, payload)
    return path.stat().st_size


def read_model_payload(path: str | Path) -> dict:
    """The raw payload, loaded with ``weights_only=True`` (a file that would run code is refused)."""
    payload = load_payload(path, FORMAT, "model", "no such model file")
    if payload.get("version") != FORMAT_VERSION:
        raise InputError(f"{path}: model format version {payload.get('version')} is not supported "
                         f"(this sceneloc reads version {FORMAT_VERSION})")
    return payload


def load_model(path: str | Path, device: str | torch.device = "cpu", encoder_file: str | Path | None = None) -> SceneModel:
    """The model file at ``path``; a head-only file gets the shipped encoder (or ``encoder_file``) back, and is
    refused where that encoder's hash is not the one it was trained with."""
    payload = read_model_payload(path)
    meta = payload["meta"]
    try:
        net = SceneCoordNet(**arch_kwargs(meta["arch"]))
        state = {k: v.float() for k, v in payload["state_dict"].items()}
        if meta["arch"].get("encoder") == "pretrained":  # head-only file: the encoder comes with the package
            encoder, digest, _ = pretrained_encoder(encoder_file)
            if digest != meta["arch"].get("encoder_hash"):
                raise InputError(f"{path}: trained with pretrained encoder {meta['arch'].get('encoder_hash')}, but "
                                 f"this sceneloc ships encoder {digest} (retrain, or install the sceneloc that made it)")
            state.update({f"encoder.{k}": v for k, v in encoder.state_dict().items()})
        net.load_state_dict(state)
        keyframes = None
        if payload.get("keyframes") is not None:
            keyframes = Keyframes.from_payload(payload["keyframes"])
    except (KeyError, RuntimeError, TypeError, ValueError, AttributeError) as e:
        raise InputError(f"{path}: sceneloc model file is damaged or incomplete ({str(e).splitlines()[0][:160]})") from None
    net.eval().to(device).to(memory_format=torch.channels_last)
    return SceneModel(net=net, meta=meta, keyframes=keyframes)


def describe_model(path: str | Path) -> dict:
    payload = read_model_payload(path)
    meta = dict(payload["meta"])
    n_params = sum(v.numel() for v in payload["state_dict"].values())
    return {"model": str(path), "format_version": payload["version"], "bytes": Path(path).stat().st_size,
            "parameters": n_params, **meta}
