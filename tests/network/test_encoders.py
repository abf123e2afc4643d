"""Frozen encoders: the shipped pretrained one, head-only model files, random-encoder BatchNorm fitting."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from sceneloc.errors import InputError
from sceneloc.network import encoders
from sceneloc.network.model import Encoder, SceneCoordNet, encoder_arch, fuse_conv_bn
from sceneloc.network.model_file import load_model, read_model_payload
from sceneloc.network.predict import predict_coords
from sceneloc.training import trainer as training

ROOT = Path(__file__).resolve().parents[2]
FAST = dict(crop=64, batch=8, scale=1.0, progress=False, device="cpu")


@pytest.fixture(scope="module")
def other_encoder(tmp_path_factory) -> Path:
    """An encoder file that is not the shipped one (random weights)."""
    torch.manual_seed(1)
    path = tmp_path_factory.mktemp("enc") / "other.pt"
    encoders.save_encoder(path, Encoder(16, 256).eval(), {"arch": {"encoder_width": 16, "channels": 256}})
    return path


def test_shipped_encoder_is_in_the_package_and_loads_safely():
    assert encoders.PRETRAINED_FILE.is_file(), "sceneloc/weights/encoder_v1.pt is missing"
    assert encoders.PRETRAINED_FILE.stat().st_size <= 10e6
    payload = torch.load(encoders.PRETRAINED_FILE, map_location="cpu", weights_only=True)
    assert payload["hash"] == encoders.state_hash(payload["state_dict"])
    enc, digest, meta = encoders.pretrained_encoder()
    assert digest == payload["hash"] and not any(p.requires_grad for p in enc.parameters())
    assert "pretraining" in meta and meta["pretraining"]["first_seed"] >= 100  # never the default scene (seed 0)


def test_tampered_encoder_file_is_refused(tmp_path, other_encoder):
    payload = torch.load(other_encoder, weights_only=True)
    k = next(iter(payload["state_dict"]))
    payload["state_dict"][k] = payload["state_dict"][k] + 1
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(InputError, match="do not match their hash"):
        encoders.read_encoder_file(tmp_path / "bad.pt")
    with pytest.raises(InputError, match="no pretrained encoder file"):
        encoders.read_encoder_file(tmp_path / "absent.pt")


def test_head_only_model_file(tiny_scene, tmp_path, other_encoder):
    r = training.train(tiny_scene, tmp_path / "m.pt", minutes=None, iterations=30, supervision="depth",
                       encoder="pretrained", **FAST)
    payload = read_model_payload(r.model_path)
    assert payload["meta"]["arch"]["encoder"] == "pretrained"
    assert payload["meta"]["arch"]["encoder_hash"] == encoders.pretrained_encoder()[1]
    assert not any(k.startswith("encoder.") for k in payload["state_dict"])
    assert r.bytes < 1e6  # the head alone
    m = load_model(r.model_path)  # the encoder comes back from the package
    shipped = encoders.pretrained_encoder()[0].state_dict()
    assert all(torch.equal(v, shipped[k]) for k, v in m.net.encoder.state_dict().items())
    # a model trained against another encoder file is refused, with the hashes named
    with pytest.raises(InputError, match="pretrained encoder"):
        load_model(r.model_path, encoder_file=other_encoder)


@pytest.mark.slow
def test_the_encoder_file_decides_the_network_architecture(tiny_scene, tmp_path):
    """An encoder file with a 1x1 last layer and a narrow layer before it gives models with those; files
    without the records mean the 3x3, 256-channel layers they were trained with."""
    torch.manual_seed(2)
    enc_file = tmp_path / "k1.pt"
    encoders.save_encoder(enc_file, Encoder(16, 256, last_kernel=1, mid_channels=128).eval(),
                          {"arch": {"encoder_width": 16, "channels": 256, "encoder_last_kernel": 1,
                                    "encoder_mid_channels": 128}})
    r = training.train(tiny_scene, tmp_path / "m.pt", minutes=None, iterations=4, supervision="depth",
                       encoder="finetune", encoder_file=str(enc_file), **FAST)
    meta = read_model_payload(r.model_path)["meta"]
    assert meta["arch"]["encoder_last_kernel"] == 1 and meta["arch"]["encoder_mid_channels"] == 128
    m = load_model(r.model_path)
    assert m.net.encoder.layers[7][0].kernel_size == (1, 1) and m.net.encoder.layers[6][0].kernel_size == (3, 3)
    assert m.net.encoder.layers[6][0].out_channels == 128 and m.net.encoder.layers[7][0].out_channels == 256
    w, h = meta["train_size"]
    rgb = np.random.default_rng(0).integers(0, 256, (h, w, 3)).astype(np.uint8)
    xyz, uv = predict_coords(m, rgb, np.asarray(meta["K"]))
    assert xyz.shape == ((h // 8) * (w // 8), 3) and np.isfinite(xyz).all()
    assert encoders.pretrained_encoder(enc_file)[0].layers[7][0].kernel_size == (1, 1)
    # the shipped file's record has no encoder_last_kernel: it stays the 3x3 network it was trained as
    assert encoder_arch(encoders.pretrained_encoder()[2])["encoder_last_kernel"] == 3
    assert encoders.pretrained_encoder()[0].layers[7][0].kernel_size == (3, 3)
    assert encoders.pretrained_encoder()[0].layers[6][0].out_channels == 256


@pytest.mark.slow
def test_pretrained_head_training_reduces_angle_error(tiny_scene, tmp_path):
    from helpers import median_angle_error

    from sceneloc.scenes.sevenscenes import load_scene

    scene = load_scene(tiny_scene)
    frames = scene.train[::10]
    before = training.train(tiny_scene, tmp_path / "a.pt", minutes=None, iterations=1, supervision="depth",
                            encoder="pretrained", **FAST)
    after = training.train(tiny_scene, tmp_path / "b.pt", minutes=None, iterations=300, supervision="depth",
                           encoder="pretrained", **FAST)
    e0 = median_angle_error(load_model(before.model_path), scene, frames)
    e1 = median_angle_error(load_model(after.model_path), scene, frames)
    assert e1 < 0.5 * e0, f"median angle error {e0:.1f} px -> {e1:.1f} px"


def test_fit_batchnorm_matches_the_first_layer_statistics():
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (48, 64)).astype(np.uint8) for _ in range(5)]
    enc = Encoder(8, 32)
    encoders.fit_batchnorm(enc, images, torch.device("cpu"), n=5)
    conv, bn = enc.layers[0][0], enc.layers[0][1]
    with torch.no_grad():
        out = [conv(torch.from_numpy((im.astype(np.float32) - 127) / 64)[None, None]) for im in images]
    mean = torch.stack([o.mean(dim=(0, 2, 3)) for o in out]).mean(0)  # equal-sized images: mean of means
    assert torch.allclose(bn.running_mean, mean, atol=1e-4)
    assert not enc.training


@pytest.mark.slow
def test_pretrain_tool_writes_a_loadable_encoder(tmp_path):
    out = tmp_path / "enc.pt"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "pretrain_encoder.py"), "--data", str(tmp_path / "data"),
                        "--out", str(out), "--scenes", "2", "--frames", "6", "--iterations", "3", "--batch", "2",
                        "--crop", "64", "--device", "cpu"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    enc, digest, meta = encoders.pretrained_encoder(out)
    assert meta["pretraining"]["steps"] == 3 and meta["pretraining"]["scenes"] == 2 and len(digest) == 16
    # --init continues from that file: with a zero learning rate the convolutions keep its weights exactly
    again = tmp_path / "enc2.pt"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "pretrain_encoder.py"), "--data", str(tmp_path / "data"),
                        "--out", str(again), "--scenes", "2", "--frames", "6", "--iterations", "2", "--batch", "2",
                        "--crop", "64", "--device", "cpu", "--lr", "0", "--init", str(out), "--soft-m", "0.05"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    enc2, _, meta2 = encoders.pretrained_encoder(again)
    assert meta2["pretraining"]["soft_m"] == 0.05 and np.isfinite(meta2["pretraining"]["final_loss"])
    assert meta2["pretraining"]["init"]["hash"] == digest and meta2["pretraining"]["init"]["pretraining"]["steps"] == 3
    convs = [k for k, v in enc.state_dict().items() if k.endswith("weight") and v.dim() == 4]
    assert convs and all(torch.equal(enc.state_dict()[k], enc2.state_dict()[k]) for k in convs)


def test_pretraining_correspondences_see_the_same_3d_point(tiny_scene):
    from sceneloc.training import pretraining as pe
    from sceneloc.training.sources import load_training_set

    ts = load_training_set(tiny_scene, supervision="depth", scale=1.0, progress=False)
    rng = np.random.default_rng(0)
    crop, checked = 64, 0
    for i, j in ((0, 2), (5, 8), (10, 11)):
        _, Ai = pe.warped_crop(ts, i, rng, crop, 0.0, 0.0)
        _, Aj = pe.warped_crop(ts, j, rng, crop, 0.0, 0.0, centre=pe.project_centre(ts, i, j, Ai, crop))
        idx, pos, _ = pe.correspondences(ts, i, j, Ai, Aj, crop)
        g = crop // 8
        cells = np.stack(np.meshgrid(np.arange(g), np.arange(g)), -1).reshape(-1, 2)[idx] * 8 + 4.0
        Xi, _ = ts.targets_at(np.full(len(idx), i), cells @ Ai[:, :2].T + Ai[:, 2])
        uv_j = (pos * 8 + 4.0) @ Aj[:, :2].T + Aj[:, 2]  # back to view j's pixels, then its depth map
        Xj, _ = ts.targets_at(np.full(len(idx), j), uv_j)
        d = np.linalg.norm(Xi - Xj, axis=1)
        assert np.nanmedian(d) < 0.02, np.nanmedian(d)  # pixel quantisation of the depth lookup only
        checked += len(idx)
    assert checked > 20


def test_folded_batchnorm_gives_the_same_coordinates_and_leaves_the_network_alone():
    torch.manual_seed(0)
    net = SceneCoordNet(center=(1.0, -2.0, 0.5), scale=3.0)
    for m in net.modules():  # BatchNorm statistics far from the identity, so that folding them matters
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.2, 3.0)
            m.weight.data.uniform_(0.5, 2.0)
            m.bias.data.uniform_(-0.5, 0.5)
    net.eval()
    x = torch.randn(2, 1, 64, 96)
    fused = fuse_conv_bn(net)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules()) == 8  # the original keeps its layers
    with torch.no_grad():
        ref, out = net(x), fused(x.contiguous(memory_format=torch.channels_last))
    assert ref.abs().max() > 1.0
    assert torch.allclose(out, ref, atol=1e-4 * float(ref.abs().max()))
