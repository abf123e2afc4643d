"""The model file (docs/formats/model_file.md): the network's weights, its metadata and its keyframes.

Written atomically, read with ``weights_only=True``: a file that would run code is refused.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from sceneloc.errors import InputError, warn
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
    # the lazy parts are built once under it: several threads may query one model (a service's workers)
    _build_lock: threading.RLock = field(default_factory=threading.RLock, repr=False, compare=False)

    @property
    def inference_net(self) -> SceneCoordNet:
        """``net`` with BatchNorm folded into the convolutions (:func:`fuse_conv_bn`), built once."""
        if self._inference_net is None:
            with self._build_lock:
                if self._inference_net is None:
                    self._inference_net = fuse_conv_bn(self.net)
        return self._inference_net

    @property
    def int8_encoder(self) -> nn.Module:
        """The encoder in int8 for CPU queries (:mod:`sceneloc.network.int8`), built once; ValueError without a record."""
        if self._int8_encoder is None:
            if not self.meta.get("int8"):
                raise ValueError("the model file has no int8 calibration")
            with self._build_lock:
                if self._int8_encoder is None:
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
    write_payload(path, _payload(net, meta, fp16, keyframes))
    return path.stat().st_size


def _payload(net: SceneCoordNet, meta: dict, fp16: bool, keyframes) -> dict:
    """What a model file holds (:func:`save_model` writes it, :func:`model_in_memory` reads it back unwritten)."""
    head_only = meta.get("arch", {}).get("encoder") == "pretrained"  # the package ships the encoder
    state = {k: (v.half() if fp16 and v.is_floating_point() and k not in ("center", "scale") else v).cpu()
             for k, v in net.state_dict().items() if not (head_only and k.startswith("encoder."))}
    payload = {"format": FORMAT, "version": FORMAT_VERSION, "meta": plain(meta), "state_dict": state}
    if keyframes is not None:
        payload["keyframes"] = keyframes.to_payload()
    return payload


def model_in_memory(net: SceneCoordNet, meta: dict, keyframes=None, device: str | torch.device = "cpu",
                    encoder_file: str | Path | None = None) -> SceneModel:
    """The :class:`SceneModel` that :func:`load_model` would give for the file ``save_model(path, net, meta,
    keyframes=keyframes)`` writes, without writing it: the same fp16 weights, plain metadata (its int8 record
    included) and keyframes, in a network of its own (``net`` is left as it is). Training validates with it."""
    return _model_from_payload(_payload(net, meta, True, keyframes), device, encoder_file, "<model in memory>")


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
    return _model_from_payload(read_model_payload(path), device, encoder_file, path)


def _model_from_payload(payload: dict, device: str | torch.device, encoder_file: str | Path | None,
                        path: str | Path) -> SceneModel:
    """The model a payload describes (``path`` names it in errors)."""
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


def model_file_problem(path: str | Path) -> str:
    """Why ``path`` is not a complete sceneloc model file ("" where it is), from its content: it loads with
    ``weights_only=True``, has the model header and version, and its metadata, weights and keyframes are there.
    A training's side files (``x.pt.ckpt``, ``x.pt.validate.pt`` of an interrupted older sceneloc) are named as such."""
    path = Path(path)
    if ".pt" in Path(path.stem).suffixes:  # x.pt.validate.pt, x.pt.ckpt: derived from another model's name
        base = path.name[:path.name.index(".pt.") + 3]
        kind = ("a training checkpoint" if path.suffix == ".ckpt"
                else "a validation copy an interrupted training left" if path.name.endswith(".validate.pt")
                else "a side file")
        return f"{kind} of {base}, not a model of its own"
    try:
        payload = read_model_payload(path)
    except InputError as e:
        return str(e).removeprefix(f"{path}: ")
    meta, state = payload.get("meta"), payload.get("state_dict")
    if not isinstance(meta, dict) or not isinstance(state, dict) or not state:
        return "not a complete model file (no metadata or no weights)"
    missing = [k for k in ("arch", "train_size", "K") if k not in meta]
    if missing:
        return f"not a complete model file (its metadata lacks {', '.join(missing)})"
    return ""


def complete_model_files(folder: str | Path) -> tuple[list[Path], list[str]]:
    """(the complete model files of ``folder``, sorted; one line per other file named like a model, ``*.pt*``,
    saying why it is not one). The content decides, not the name alone: a truncated ``x.pt`` is not a model."""
    models, skipped = [], []
    for f in sorted(Path(folder).iterdir()):
        if not f.is_file() or ".pt" not in f.suffixes:
            continue
        why = model_file_problem(f)
        if why:
            skipped.append(f"{f}: skipped: {why}")
        else:
            models.append(f)
    return models, skipped


def folder_model_files(folder: str | Path) -> list[Path]:
    """:func:`complete_model_files` of a folder as scene selection and the service take them: a warning line for
    each skipped file, InputError where no model remains."""
    found, skipped = complete_model_files(folder)
    for line in skipped:
        warn(line)
    if not found:
        more = f" ({len(skipped)} other *.pt* files skipped, see above)" if skipped else ""
        raise InputError(f"{folder}: folder holds no model files (complete *.pt files){more}")
    return found

