"""The scene coordinate regressor: encoder, head, and the architecture records model and encoder files keep.

The network is an encoder (image -> features at stride 8) and a head (features -> XYZ), so that a frozen
pretrained encoder can replace the per-scene one and only the head is trained (fast mapping). The head
predicts coordinates relative to the scene's centre and scale, which are stored in the model.
"""
from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

OUTPUT_STRIDE = 8


def conv_bn(cin: int, cout: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Encoder(nn.Module):
    """Grayscale image (b, 1, h, w), normalised -> features (b, C, h/8, w/8); receptive field 75 px.

    ``last_kernel`` 1 makes the last layer a 1x1 convolution (receptive field 59 px): that layer, 256 -> 256
    channels 3x3, was 42% of the encoder's multiply-adds. ``mid_channels`` (default ``out_channels``) is the
    width of the layer before it; 128 keeps the receptive field at about half the cost of both layers.

    Early downsampling keeps it cheap on a CPU: 640x480 runs in about 16 ms in bf16 on 2 cores.
    """

    def __init__(self, width: int = 16, out_channels: int = 256, last_kernel: int = 3, mid_channels: int | None = None):
        super().__init__()
        w = width
        mid = mid_channels or out_channels
        self.out_channels = out_channels
        self.layers = nn.Sequential(
            conv_bn(1, w, 2), conv_bn(w, 2 * w),  # /2
            conv_bn(2 * w, 4 * w, 2), conv_bn(4 * w, 4 * w),  # /4
            conv_bn(4 * w, 8 * w, 2), conv_bn(8 * w, 8 * w),  # /8
            conv_bn(8 * w, mid), conv_bn(mid, out_channels, k=last_kernel),
        )

    @classmethod
    def from_arch(cls, arch: dict) -> "Encoder":
        """The encoder an architecture record (``encoder_arch``) describes."""
        return cls(arch["encoder_width"], arch["channels"], arch["encoder_last_kernel"], arch["encoder_mid_channels"])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class Head(nn.Module):
    """Per-pixel MLP (1x1 convs) from features to normalised XYZ, with a residual block."""

    def __init__(self, in_channels: int = 256, hidden: int = 256):
        super().__init__()
        self.inp = nn.Sequential(nn.Conv2d(in_channels, hidden, 1), nn.ReLU(inplace=True))
        self.block = nn.Sequential(nn.Conv2d(hidden, hidden, 1), nn.ReLU(inplace=True), nn.Conv2d(hidden, hidden, 1))
        self.out = nn.Sequential(nn.ReLU(inplace=True), nn.Conv2d(hidden, hidden, 1), nn.ReLU(inplace=True),
                                 nn.Conv2d(hidden, 3, 1))

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        h = self.inp(f)
        return self.out(h + self.block(h))


def fuse_conv_bn(module: nn.Module) -> nn.Module:
    """A frozen inference copy of ``module`` with every conv + BatchNorm pair folded into one conv.

    Same outputs as ``module.eval()`` up to rounding, without eval-mode BatchNorm's separate pass over every
    feature map (faster: ``benchmarks/bench_step.py``; docs/method.md, "Figures behind the code"). Used for
    queries and for building the feature buffer, never for training.
    """
    fused = copy.deepcopy(module).eval()
    for seq in fused.modules():
        if isinstance(seq, nn.Sequential):
            for i in range(len(seq) - 1):
                if isinstance(seq[i], nn.Conv2d) and isinstance(seq[i + 1], nn.BatchNorm2d):
                    seq[i], seq[i + 1] = fuse_conv_bn_eval(seq[i], seq[i + 1]), nn.Identity()
    for prm in fused.parameters():
        prm.requires_grad_(False)
    return fused.to(memory_format=torch.channels_last)  # new conv weights come out in the default layout


class SceneCoordNet(nn.Module):
    """Image (b, 1, h, w) normalised grayscale -> world XYZ (b, 3, h/8, w/8) in metres."""

    def __init__(self, center=(0.0, 0.0, 0.0), scale: float = 1.0, encoder_width: int = 16, channels: int = 256,
                 head_hidden: int = 256, encoder_last_kernel: int = 3, encoder_mid_channels: int | None = None):
        super().__init__()
        self.encoder = Encoder(encoder_width, channels, encoder_last_kernel, encoder_mid_channels)
        self.head = Head(channels, head_hidden)
        self.register_buffer("center", torch.tensor(center, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor(float(scale)))

    def forward(self, image_b1hw: torch.Tensor) -> torch.Tensor:
        return self.head_forward(self.encoder(image_b1hw))

    def head_forward(self, features: torch.Tensor) -> torch.Tensor:
        # offset added in fp32 even under autocast: metre-scale coordinates need the precision
        return self.head(features).float() * self.scale + self.center


def normalise_gray(gray: np.ndarray) -> np.ndarray:
    """Grey levels (0..255, any shape) -> the network's input scale, float32."""
    return (np.asarray(gray, np.float32) - 127.0) / 64.0


def to_network_input(rgb_hw3: np.ndarray) -> torch.Tensor:
    """RGB uint8 -> normalised grayscale (1, 1, h, w)."""
    gray = rgb_hw3.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    return torch.from_numpy(normalise_gray(gray))[None, None]


def output_pixel_centers(height: int, width: int, stride: int = OUTPUT_STRIDE) -> np.ndarray:
    """Pixel coordinates (h/8, w/8, 2) in the network input image that the output cells stand for."""
    hh, ww = height // stride, width // stride
    u, v = np.meshgrid(np.arange(ww) * stride + stride / 2, np.arange(hh) * stride + stride / 2)
    return np.stack([u, v], -1).astype(np.float64)


# --- model file ------------------------------------------------------------------------------------


ARCH_KEYS = ("encoder_width", "channels", "head_hidden", "encoder_last_kernel",
             "encoder_mid_channels")  # SceneCoordNet's sizes
ENCODER_ARCH_KEYS = ("encoder_width", "channels", "encoder_last_kernel",
                     "encoder_mid_channels")  # what an encoder file's arch records


def _with_defaults(arch: dict) -> dict:
    """``arch`` with the values files written before a key existed mean."""
    return {"encoder_last_kernel": 3, "encoder_mid_channels": arch["channels"], **arch}


def arch_kwargs(arch: dict) -> dict:
    """SceneCoordNet's size arguments from a model's ``arch`` record."""
    arch = _with_defaults(arch)
    return {k: arch[k] for k in ARCH_KEYS}


def encoder_arch(encoder_meta: dict) -> dict:
    """The encoder architecture an encoder file's metadata records."""
    arch = _with_defaults(encoder_meta["arch"])
    return {k: arch[k] for k in ENCODER_ARCH_KEYS}


