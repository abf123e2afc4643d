"""The scene coordinate regressor and its model file (see docs/formats/model_file.md).

The network is an encoder (image -> features at stride 8) and a head (features -> XYZ), so that a frozen
pretrained encoder can replace the per-scene one and only the head is trained (fast mapping). The head
predicts coordinates relative to the scene's centre and scale, which are stored in the model.
"""
from __future__ import annotations

import functools
import io
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from sceneloc.files import write_bytes_atomic
from sceneloc.errors import InputError

FORMAT = "sceneloc-model"
FORMAT_VERSION = 1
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
    feature map: on a 320x240 view the default encoder went from 38 to 32 ms and the whole network from 47 to
    43 ms (2 threads, AVX-512 CPU without bf16; ``benchmarks/bench_step.py --threads 2``). Used for queries and for building the feature buffer, never for training.
    """
    import copy

    from torch.nn.utils.fusion import fuse_conv_bn_eval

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


def pick_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is available (use --device auto or cpu)")
    return torch.device(device)


@functools.lru_cache(maxsize=1)
def cpu_has_fast_bf16() -> bool:
    """Whether this CPU computes in bf16 natively (AMX or AVX-512 BF16).

    Measured: with AMX, bf16 runs the encoder about 4x faster than fp32; on an AVX-512 CPU without BF16 it
    runs 2.6x slower (320x240 on one thread: 206 ms against 79 ms), so bf16 is used only where it pays.
    ``SCENELOC_CPU_BF16=0/1`` overrides the detection.
    """
    forced = os.environ.get("SCENELOC_CPU_BF16")
    if forced in ("0", "1"):
        return forced == "1"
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
    if device.type == "cpu":
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled and cpu_has_fast_bf16())
    return torch.autocast(device.type, dtype=torch.float16, enabled=enabled)


# --- model file ------------------------------------------------------------------------------------

@dataclass
class ModelFile:
    """What a model file holds: the network and its plain metadata."""

    net: SceneCoordNet
    meta: dict = field(default_factory=dict)
    keyframes: object = None  # sceneloc.keyframes.Keyframes (None in files without them)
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
        """The encoder in int8 for CPU queries (:mod:`sceneloc.int8`), built once; ValueError without a record."""
        if self._int8_encoder is None:
            from sceneloc.network import int8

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


def save_model(path: str | Path, net: SceneCoordNet, meta: dict, fp16: bool = True, keyframes=None) -> int:
    """Write the model atomically (temporary file, then rename). Returns the file size in bytes.

    ``keyframes`` (:class:`sceneloc.keyframes.Keyframes`) go into the file too, for precise queries."""
    path = Path(path)
    head_only = meta.get("arch", {}).get("encoder") == "pretrained"  # the package ships the encoder
    state = {k: (v.half() if fp16 and v.is_floating_point() and k not in ("center", "scale") else v).cpu()
             for k, v in net.state_dict().items() if not (head_only and k.startswith("encoder."))}
    payload = {"format": FORMAT, "version": FORMAT_VERSION, "meta": _plain(meta), "state_dict": state}
    if keyframes is not None:
        payload["keyframes"] = keyframes.to_payload()
    write_payload(path, payload)
    return path.stat().st_size


def write_payload(path: str | Path, payload: dict) -> None:
    """torch.save a payload of tensors and plain data atomically (temporary file, then rename)."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    write_bytes_atomic(Path(path), buf.getvalue())


def load_payload(path: str | Path, fmt: str, kind: str, missing: str) -> dict:
    """A payload dict with header ``fmt``, loaded with ``weights_only=True`` (a file that would run code is
    refused); ``kind`` names the file in errors, ``missing`` is the error for an absent file."""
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


def _plain(x):
    """Metadata as plain Python types only (what weights_only loading accepts)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, str):  # str subclasses (torch.__version__) are refused by weights_only loading
        return str(x)
    return x


def read_model_payload(path: str | Path) -> dict:
    """The raw payload, loaded with ``weights_only=True`` (a file that would run code is refused)."""
    payload = load_payload(path, FORMAT, "model", "no such model file")
    if payload.get("version") != FORMAT_VERSION:
        raise InputError(f"{path}: model format version {payload.get('version')} is not supported "
                         f"(this sceneloc reads version {FORMAT_VERSION})")
    return payload


def load_model(path: str | Path, device: str | torch.device = "cpu") -> ModelFile:
    payload = read_model_payload(path)
    meta = payload["meta"]
    try:
        net = SceneCoordNet(**arch_kwargs(meta["arch"]))
        state = {k: v.float() for k, v in payload["state_dict"].items()}
        if meta["arch"].get("encoder") == "pretrained":  # head-only file: the encoder comes with the package
            from sceneloc.network.encoders import pretrained_encoder

            encoder, digest, _ = pretrained_encoder()
            if digest != meta["arch"].get("encoder_hash"):
                raise InputError(f"{path}: trained with pretrained encoder {meta['arch'].get('encoder_hash')}, but "
                                 f"this sceneloc ships encoder {digest} (retrain, or install the sceneloc that made it)")
            state.update({f"encoder.{k}": v for k, v in encoder.state_dict().items()})
        net.load_state_dict(state)
        keyframes = None
        if payload.get("keyframes") is not None:
            from sceneloc.localization.keyframes import Keyframes

            keyframes = Keyframes.from_payload(payload["keyframes"])
    except (KeyError, RuntimeError, TypeError, ValueError, AttributeError) as e:
        raise InputError(f"{path}: sceneloc model file is damaged or incomplete ({str(e).splitlines()[0][:160]})") from None
    net.eval().to(device).to(memory_format=torch.channels_last)
    return ModelFile(net=net, meta=meta, keyframes=keyframes)


def describe_model(path: str | Path) -> dict:
    payload = read_model_payload(path)
    meta = dict(payload["meta"])
    n_params = sum(v.numel() for v in payload["state_dict"].values())
    return {"model": str(path), "format_version": payload["version"], "bytes": Path(path).stat().st_size,
            "parameters": n_params, **meta}


def resize_for_network(rgb_hw3: np.ndarray, K: np.ndarray, net_K: np.ndarray) -> np.ndarray:
    """The image resized so that its focal length matches the network's (the scale it learned), to a size the
    output stride divides."""
    import cv2

    h, w = rgb_hw3.shape[:2]
    s = float(np.sqrt(net_K[0, 0] * net_K[1, 1] / (K[0, 0] * K[1, 1])))
    nw = max(OUTPUT_STRIDE, int(round(w * s / OUTPUT_STRIDE)) * OUTPUT_STRIDE)
    nh = max(OUTPUT_STRIDE, int(round(h * s / OUTPUT_STRIDE)) * OUTPUT_STRIDE)
    return cv2.resize(rgb_hw3, (nw, nh), interpolation=cv2.INTER_AREA) if (nw, nh) != (w, h) else rgb_hw3


@torch.no_grad()
def predict_coords(model: ModelFile, rgb_hw3: np.ndarray, K: np.ndarray,
                   int8: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Scene coordinates for an image of any size and camera.

    The image is resized so that its focal length matches the training camera's (the scale the network
    learned), the network runs, and each output cell is mapped back to pixel coordinates of the given image.
    ``int8`` runs the encoder in int8 (CPU; :attr:`ModelFile.int8_encoder`), the head in fp32.
    Returns (xyz_n3 in world metres, uv_n2 in pixels of the given image) for all output cells.
    """
    xyz, uv, _ = predict_query(model, rgb_hw3, K, int8=int8, descriptor=False)
    return xyz, uv


@torch.no_grad()
def predict_query(model: ModelFile, rgb_hw3: np.ndarray, K: np.ndarray, int8: bool = False,
                  descriptor: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """:func:`predict_coords` plus the image's global descriptor (GeM of the encoder's features, for
    keyframe retrieval; None with ``descriptor=False``)."""
    h, w = rgb_hw3.shape[:2]
    img = resize_for_network(rgb_hw3, K, model.K)
    nh, nw = img.shape[:2]
    net = model.inference_net
    device = next(net.parameters()).device
    x = to_network_input(img).to(device).contiguous(memory_format=torch.channels_last)
    if int8:
        feats = model.int8_encoder(x.cpu())
        out = net.head_forward(feats)
    else:
        with autocast(device):
            feats = net.encoder(x)
            out = net.head_forward(feats)
    coords = out[0].permute(1, 2, 0).reshape(-1, 3).float().cpu().numpy().astype(np.float64)
    uv = output_pixel_centers(nh, nw).reshape(-1, 2) * [w / nw, h / nh]
    gem_c = None
    if descriptor:
        from sceneloc.localization.keyframes import gem

        gem_c = gem(feats)
    return coords, uv, gem_c
