"""An int8 encoder for queries on a CPU (PyTorch's eager post-training quantization, oneDNN kernels).

On a 2-core CPU without AVX-512 the fp32 encoder is compute-bound, so int8 is the way to a faster query.
Training calibrates the activation ranges on its own views and stores them in the model file
(``meta["int8"]``); loading builds the int8 encoder from the fp32 weights and those ranges. The first
layer stays fp32 (quantizing its 16-channel output moved the coordinates most), and so does the head.
Figures: docs/experiments/2026-12-17_int8-queries.md and docs/method.md, "Figures behind the code".
"""
from __future__ import annotations

import copy
import warnings

import torch
import torch.ao.quantization as tq
from torch import nn

ENGINE = "onednn"
FIRST_LAYER = 1  # encoder layers before this one run in fp32
CALIBRATION_VIEWS = 12  # about 1 s on 2 cores at 320x240 (histogram observers); counted in the training budget


def available() -> bool:
    """Whether this torch build has the int8 kernels used here."""
    return ENGINE in torch.backends.quantized.supported_engines


def _split(fused_encoder: nn.Module) -> tuple[nn.Sequential, list[nn.Conv2d]]:
    """(the fp32 layers before FIRST_LAYER, the convolutions after: each layer is conv, Identity, ReLU once folded)."""
    layers = list(fused_encoder.layers)
    convs = [next(m for m in seq if isinstance(m, nn.Conv2d)) for seq in layers[FIRST_LAYER:]]
    return copy.deepcopy(nn.Sequential(*layers[:FIRST_LAYER])), [copy.deepcopy(c) for c in convs]


def _build(fused_encoder: nn.Module, activation_qconfigs: list | None):
    torch.backends.quantized.engine = ENGINE
    before, convs = _split(fused_encoder)
    body = nn.Sequential(*[m for c in convs for m in (c, nn.ReLU())])
    tq.fuse_modules(body, [[str(i), str(i + 1)] for i in range(0, len(body), 2)], inplace=True)
    stub = tq.QuantStub()
    observed = [stub, *body[::2]]  # the input's quantizer and each fused conv + ReLU (the others are Identity)
    model = nn.Sequential(before, stub, body, tq.DeQuantStub()).eval().cpu()
    default = tq.get_default_qconfig(ENGINE)
    model.qconfig = default
    before.qconfig = None
    if activation_qconfigs is not None:  # fixed ranges from calibration: no observers to feed
        for module, (scale, zero_point) in zip(observed, activation_qconfigs):
            module.qconfig = tq.QConfig(weight=default.weight, activation=tq.FixedQParamsObserver.with_args(
                scale=float(scale), zero_point=int(zero_point), dtype=torch.quint8, quant_min=0, quant_max=255))
    tq.prepare(model, inplace=True)
    return model, observed


@torch.no_grad()
def calibrate(fused_encoder: nn.Module, inputs: list[torch.Tensor]) -> dict:
    """Activation ranges of the int8 layers from network inputs (1, 1, h, w): the model file's ``int8`` record."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # eager quantization's deprecation notice (torch is pinned)
        model, observed = _build(fused_encoder, None)
        for x in inputs:
            model(x.cpu().float())
        qparams = []
        for module in observed:
            scale, zero_point = module.activation_post_process.calculate_qparams()
            qparams.append([float(scale.reshape(-1)[0]), int(zero_point.reshape(-1)[0])])
    return {"engine": ENGINE, "first_layer": FIRST_LAYER, "activations": qparams}


def quantized_encoder(fused_encoder: nn.Module, record: dict) -> nn.Module:
    """The int8 encoder (CPU) for a model file's ``int8`` record; ValueError if the record does not fit."""
    if record.get("engine") != ENGINE or record.get("first_layer") != FIRST_LAYER:
        raise ValueError(f"int8 record for engine {record.get('engine')}, first layer {record.get('first_layer')}")
    if len(record["activations"]) != len(fused_encoder.layers) - FIRST_LAYER + 1:
        raise ValueError(f"int8 record has {len(record['activations'])} activation ranges for "
                         f"{len(fused_encoder.layers)} encoder layers")

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model, _ = _build(fused_encoder, record["activations"])
        return tq.convert(model, inplace=True)
