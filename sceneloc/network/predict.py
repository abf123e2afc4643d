"""Scene coordinates for an image of any size and camera, from a loaded model file."""
from __future__ import annotations

import cv2
import numpy as np
import torch

from sceneloc.network.keyframes import gem
from sceneloc.network.model import OUTPUT_STRIDE, output_pixel_centers, to_network_input
from sceneloc.network.model_file import SceneModel
from sceneloc.runtime import autocast


def resize_for_network(rgb_hw3: np.ndarray, K: np.ndarray, net_K: np.ndarray) -> np.ndarray:
    """The image resized so that its focal length matches the network's (the scale it learned), to a size the
    output stride divides."""
    h, w = rgb_hw3.shape[:2]
    s = float(np.sqrt(net_K[0, 0] * net_K[1, 1] / (K[0, 0] * K[1, 1])))
    nw = max(OUTPUT_STRIDE, int(round(w * s / OUTPUT_STRIDE)) * OUTPUT_STRIDE)
    nh = max(OUTPUT_STRIDE, int(round(h * s / OUTPUT_STRIDE)) * OUTPUT_STRIDE)
    return cv2.resize(rgb_hw3, (nw, nh), interpolation=cv2.INTER_AREA) if (nw, nh) != (w, h) else rgb_hw3


@torch.no_grad()
def predict_coords(model: SceneModel, rgb_hw3: np.ndarray, K: np.ndarray,
                   int8: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Scene coordinates for an image of any size and camera.

    The image is resized so that its focal length matches the training camera's (the scale the network
    learned), the network runs, and each output cell is mapped back to pixel coordinates of the given image.
    ``int8`` runs the encoder in int8 (CPU; :attr:`SceneModel.int8_encoder`), the head in fp32.
    Returns (xyz_n3 in world metres, uv_n2 in pixels of the given image) for all output cells.
    """
    xyz, uv, _ = predict_query(model, rgb_hw3, K, int8=int8, descriptor=False)
    return xyz, uv


@torch.no_grad()
def predict_query(model: SceneModel, rgb_hw3: np.ndarray, K: np.ndarray, int8: bool = False,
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
        gem_c = gem(feats)
    return coords, uv, gem_c
