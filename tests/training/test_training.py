import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch
from helpers import median_angle_error

from sceneloc.errors import InputError
from sceneloc.network.model_file import load_model, read_model_payload
from sceneloc.scenes.sevenscenes import load_scene
from sceneloc.training import trainer as training

FAST = dict(crop=64, batch=8, scale=1.0, progress=False, device="cpu")


@pytest.fixture(scope="module")
def untrained(tiny_scene, tmp_path_factory):
    path = tmp_path_factory.mktemp("m") / "untrained.pt"
    training.train(tiny_scene, path, minutes=None, iterations=1, supervision="depth", **FAST)
    return path


@pytest.mark.slow
@pytest.mark.parametrize("supervision", ["depth", "none"])
def test_training_reduces_angle_error(tiny_scene, tmp_path, untrained, supervision):
    scene = load_scene(tiny_scene)
    frames = scene.train[::10]
    before = median_angle_error(load_model(untrained), scene, frames)
    r = training.train(tiny_scene, tmp_path / "m.pt", minutes=None, iterations=250, supervision=supervision, **FAST)
    after = median_angle_error(load_model(r.model_path), scene, frames)
    assert r.iterations == 250 and r.supervision == supervision
    # poses only: no 3D target pulls the points, so a few hundred steps move the angle error less
    factor = 0.5 if supervision == "depth" else 0.75
    assert after < factor * before, f"{supervision}: median angle error {before:.1f} px -> {after:.1f} px"


def test_save_load_roundtrip(tiny_scene, untrained):
    payload = read_model_payload(untrained)
    meta = payload["meta"]
    assert meta["arch"]["name"] == "sceneloc-fcn" and meta["train_size"] == [160, 120]
    assert np.allclose(meta["K"], load_scene(tiny_scene).K)
    m = load_model(untrained)
    assert torch.allclose(m.net.center.flatten(), torch.tensor(meta["center"], dtype=torch.float32))
    assert all(v.dtype == torch.float16 for k, v in payload["state_dict"].items()
               if v.is_floating_point() and k not in ("center", "scale"))
    assert untrained.stat().st_size < 8e6


def test_refuses_foreign_and_tampered_files(tmp_path, untrained):
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(InputError, match="not a sceneloc model file"):
        load_model(tmp_path / "foreign.pt")
    data = untrained.read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="not a sceneloc model file"):
        load_model(tmp_path / "truncated.pt")
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    with open(tmp_path / "evil.pt", "wb") as f:
        pickle.dump({"format": "sceneloc-model", "x": Evil()}, f)
    with pytest.raises(InputError):
        load_model(tmp_path / "evil.pt")
    assert not marker.exists()


def test_interrupt_then_resume(tiny_scene, tmp_path, monkeypatch):
    model = tmp_path / "m.pt"
    real = training.make_batch
    calls = {"n": 0}

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 13:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(training, "make_batch", flaky)
    with pytest.raises(KeyboardInterrupt):
        training.train(tiny_scene, model, minutes=None, iterations=20, supervision="depth", head_fraction=0, head_warmup=0, **FAST)
    ckpt = training.checkpoint_path(model)
    assert ckpt.exists() and not model.exists()
    assert torch.load(ckpt, weights_only=True)["state"]["step"] == 12
    r = training.train(tiny_scene, model, minutes=None, iterations=20, supervision="depth", head_fraction=0, head_warmup=0,
                       resume=True, **FAST)
    assert r.iterations == 20 and model.exists() and not ckpt.exists()


def test_cli_bad_input(tmp_path):
    r = subprocess.run([sys.executable, "-m", "sceneloc", "train", str(tmp_path / "nope"), str(tmp_path / "m.pt")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "no such folder" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "m.pt").exists()


def test_head_flat_equals_head_convolutions():
    from sceneloc.network.model import Head
    from sceneloc.training.buffer import head_flat

    head = Head(32, 16).eval()
    f = torch.randn(2, 32, 3, 4)
    conv = head(f).permute(0, 2, 3, 1).reshape(-1, 3)
    flat = head_flat(head, f.permute(0, 2, 3, 1).reshape(-1, 32))
    assert torch.allclose(conv, flat, atol=1e-5)


@pytest.mark.slow
def test_buffer_cells_carry_their_source_pixels(tiny_scene):
    from sceneloc.network.model import SceneCoordNet
    from sceneloc.training.buffer import build_buffer
    from sceneloc.training.sources import load_training_set

    ts = load_training_set(tiny_scene, progress=False)
    buf = build_buffer(SceneCoordNet().encoder, ts, torch.device("cpu"), passes=2, progress=False)
    n_cells = (120 // 8) * (160 // 8)
    assert len(buf) > len(ts.images) * n_cells  # the augmented pass adds cells
    # pass 0 is unaugmented: its cells sit on the stride-8 grid and their targets are the depth's 3D points
    assert np.allclose(buf.uv[:n_cells, 0] % 8, 4) and np.allclose(buf.uv[:n_cells, 1] % 8, 4)
    assert (buf.frame[:n_cells] == buf.frame[0]).all()  # views in random order, one view's cells together
    scene = load_scene(tiny_scene)
    f = scene.train[int(buf.frame[0])]
    from sceneloc.geometry import backproject_depth

    X = backproject_depth(scene.load_depth(f), scene.K, f.world_from_cam)
    u, v = buf.uv[:n_cells].astype(int).T
    ok = np.isfinite(buf.target[:n_cells, 0])
    assert ok.mean() > 0.9
    assert np.abs(X[v, u][ok] - buf.target[:n_cells][ok]).max() < 0.01
    # every cell, the augmented ones off the grid too: its target lies on its own pixel's ray, at its depth
    ok = np.isfinite(buf.target[:, 0])
    T = ts.cam_from_world[buf.frame[ok]]
    cam = np.einsum("nij,nj->ni", T[:, :3, :3], buf.target[ok]) + T[:, :3, 3]
    px = np.einsum("nij,nj->ni", ts.Ks[buf.frame[ok]], cam)
    assert np.abs(px[:, :2] / px[:, 2:] - buf.uv[ok]).max() < 1e-3
    assert np.abs(cam[:, 2] - buf.depth[ok]).max() < 1e-4


def test_buffer_time_cap_keeps_views_from_the_whole_scene(tiny_scene):
    """max_seconds=0 stops after the minimum of 8 views, drawn from across the sequence, all unaugmented."""
    from sceneloc.network.model import SceneCoordNet
    from sceneloc.training.buffer import build_buffer
    from sceneloc.training.sources import load_training_set

    ts = load_training_set(tiny_scene, progress=False)
    assert len(ts.images) > 8
    buf = build_buffer(SceneCoordNet().encoder, ts, torch.device("cpu"), passes=2, progress=False, max_seconds=0.0)
    views = np.unique(buf.frame)
    assert len(views) == 8 and len(buf) == 8 * (120 // 8) * (160 // 8)
    assert views.max() - views.min() > len(ts.images) / 2  # random order, not the first eight


@pytest.mark.parametrize("tilt_deg", [0.0, 12.0])
def test_augmented_crops_keep_their_source_pixels(tiny_scene, monkeypatch, tilt_deg):
    """The crop's pixel at each output cell is the source image at the cell's recorded source pixel,
    also through a perspective (tilt) warp."""
    import cv2

    from sceneloc.training import batches
    from sceneloc.training.sources import load_training_set

    ts = load_training_set(tiny_scene, progress=False)
    monkeypatch.setattr(batches, "crop_affine", lambda rng, W, H, crop: _forced_affine(W, H, crop))
    imgs, frame, uv, target, depth, inside = batches.make_batch(ts, np.random.default_rng(1), 2, 64, augment=False)
    imgs_aug, frame_a, uv_a, *_ = batches.make_batch(ts, np.random.default_rng(1), 2, 64, augment=True,
                                                     tilt_deg=tilt_deg)
    if tilt_deg:  # a perspective warp: the source pixels of a row of cells are no longer evenly spaced
        steps = np.diff(uv_a[:8], axis=0)
        assert np.ptp(np.linalg.norm(steps, axis=1)) > 0.05
    g = 64 // 8
    for b in range(2):
        src = ts.images[frame_a[b * g * g]].astype(np.float32)
        crop = imgs_aug[b] * 64 + 127
        sel = slice(b * g * g, (b + 1) * g * g)
        ok = (uv_a[sel, 0] > 1) & (uv_a[sel, 0] < 159) & (uv_a[sel, 1] > 1) & (uv_a[sel, 1] < 119)
        # crop pixel centre (8j + 4, 8i + 4) in COLMAP convention = OpenCV (8j + 3.5, 8i + 3.5)
        at_cells = np.array([cv2.getRectSubPix(crop, (1, 1), (8 * j + 3.5, 8 * i + 3.5))[0, 0]
                             for i in range(g) for j in range(g)])
        at_src = np.array([cv2.getRectSubPix(src, (1, 1), (u - 0.5, v - 0.5))[0, 0] for u, v in uv_a[sel]])
        gain = np.polyfit(at_src[ok], at_cells[ok], 1)  # brightness augmentation is an affine change
        diff = np.abs(np.polyval(gain, at_src[ok]) - at_cells[ok])
        assert np.median(diff) < 2 and np.percentile(diff, 80) < 4  # a wrong rotation or offset gives tens


def _forced_affine(W, H, crop):
    a, s = np.deg2rad(15), 1.3
    L = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) / s
    c = np.array([W / 2, H / 2])
    return np.hstack([L, (c - L @ [crop / 2, crop / 2])[:, None]])


def test_map_folder_targets_and_tracks_agree_with_geometry(tiny_scene, tmp_path):
    """From a `sceneloc map --poses-from` folder: each SfM target projects onto its own pixel, and the other
    view a track offers sees the same point at the pixel recorded there (the multi-view loss's input)."""
    from sceneloc.geometry import project
    from sceneloc.mapping.build import map_images
    from sceneloc.training.sources import load_training_set

    map_images(tiny_scene, tmp_path / "map", poses_from=tiny_scene)
    ts = load_training_set(tmp_path / "map", progress=False)
    assert ts.supervision == "sfm" and len(ts.images) == 60
    rng = np.random.default_rng(0)
    frame = rng.integers(0, len(ts.images), 20000)
    uv = np.stack([rng.uniform(0, 160, 20000), rng.uniform(0, 120, 20000)], 1)
    target, _ = ts.targets_at(frame, uv)
    ok = np.isfinite(target[:, 0])
    assert ok.sum() > 100
    for f, u, X in zip(frame[ok][:200], uv[ok][:200], target[ok][:200]):
        px, _ = project(ts.Ks[f], ts.cam_from_world[f], X[None].astype(float))
        assert np.linalg.norm(px[0] - u) < 4 * 1.5  # within the 4-px raster cell the target was stored in
    cells, f2, uv2 = ts.track_views(frame, uv, rng)
    errs = [np.linalg.norm(project(ts.Ks[g], ts.cam_from_world[g], target[c][None].astype(float))[0][0] - w)
            for c, g, w in zip(cells[:500], f2[:500], uv2[:500])]
    assert np.median(errs) < 1.0
    r = training.train(tmp_path / "map", tmp_path / "m.pt", minutes=None, iterations=10, **FAST)
    assert r.supervision == "sfm" and r.model_path.exists()
    # a map triangulated from a scene's known poses holds that scene's video: its keyframes are triangulated,
    # with ORB at one scale as for the scene itself; an SfM map (no poses_from) is a photo collection: 8 scales
    kf = load_model(r.model_path).keyframes
    assert kf.lift == "triangulation" and kf.orb_levels == 1 and kf.offsets[-1] > 0
    import json

    from sceneloc.training.keyframes import training_views

    doc = json.loads((tmp_path / "map" / "map.json").read_text())
    assert training_views(tmp_path / "map", use_depth=False)[1] is False
    doc["options"]["poses_from"] = None
    (tmp_path / "map" / "map.json").write_text(json.dumps(doc))
    assert training_views(tmp_path / "map", use_depth=False)[1] is True


def test_head_warmup_runs_head_then_end_to_end_then_head(tiny_scene, tmp_path, monkeypatch):
    calls = {"batch": 0, "buffer": 0}
    real_batch, real_buffer = training.make_batch, training.build_buffer

    def count_batch(*a, **k):
        calls["batch"] += 1
        return real_batch(*a, **k)

    def count_buffer(*a, **k):
        calls["buffer"] += 1
        return real_buffer(*a, **k)

    monkeypatch.setattr(training, "make_batch", count_batch)
    monkeypatch.setattr(training, "build_buffer", count_buffer)
    r = training.train(tiny_scene, tmp_path / "m.pt", minutes=None, iterations=30, supervision="depth",
                       head_warmup=0.3, head_fraction=0.3, buffer_passes=1, **FAST)
    # 30 iterations: 9 head steps on the pretrained features, 12 end to end, 9 on the tuned features
    assert r.iterations == 30 and calls == {"batch": 12, "buffer": 2}
    training_meta = read_model_payload(r.model_path)["meta"]["training"]
    assert training_meta["head_warmup"] == 0.3 and training_meta["phase_steps"] == [9, 12, 9]
    from sceneloc.network import int8

    if int8.available():  # calibrated once the encoder is final: the input and each int8 layer's output
        record = read_model_payload(r.model_path)["meta"]["int8"]
        n_layers = len(load_model(r.model_path).net.encoder.layers)
        assert len(record["activations"]) == n_layers - int8.FIRST_LAYER + 1
        assert all(scale > 0 and 0 <= zero_point <= 255 for scale, zero_point in record["activations"])
    with pytest.raises(InputError, match="head_warmup"):
        training.train(tiny_scene, tmp_path / "x.pt", iterations=5, head_warmup=0.6, head_fraction=0.5, **FAST)


def test_cpu_autocast_uses_bf16_only_where_the_cpu_has_it(monkeypatch):
    """bf16 autocast is 2.6x slower than fp32 on AVX-512 CPUs without BF16: it follows the detection."""
    from sceneloc import runtime

    conv = torch.nn.Conv2d(1, 4, 3)
    x = torch.randn(1, 1, 8, 8)
    for fast, dtype in ((False, torch.float32), (True, torch.bfloat16)):
        monkeypatch.setattr(runtime, "cpu_has_fast_bf16", lambda fast=fast: fast)
        with runtime.autocast(torch.device("cpu")):
            assert conv(x).dtype == dtype


def test_training_threads_do_not_outlive_the_training(tiny_scene, tmp_path):
    before = torch.get_num_threads()
    want = 1 if before > 1 else 2
    training.train(tiny_scene, tmp_path / "m.pt", minutes=None, iterations=2, supervision="depth", threads=want, **FAST)
    assert torch.get_num_threads() == before  # the benchmark's queries ran on one thread when this leaked


def test_a_scene_without_depth_trains_on_points_triangulated_from_its_poses(tiny_scene, tmp_path):
    """--supervision auto on a depthless scene with known poses: SIFT points triangulated from those poses are
    the targets (with tracks), and they lie on the surfaces the removed depth maps saw."""
    import shutil

    from sceneloc.geometry import backproject_depth
    from sceneloc.training.sources import load_training_set

    shutil.copytree(tiny_scene, tmp_path / "room", ignore=shutil.ignore_patterns("*.depth.png"))
    ts = load_training_set(tmp_path / "room", progress=False)
    assert ts.supervision == "sfm" and ts.triangulation_s > 0 and ts.cameras == [] and ts.tracks
    scene = load_scene(tiny_scene)
    by_name = {f.name: f for f in scene.train}
    rng = np.random.default_rng(0)
    frame = rng.integers(0, len(ts.images), 20000)
    uv = np.stack([rng.uniform(0, 160, 20000), rng.uniform(0, 120, 20000)], 1)
    target, _ = ts.targets_at(frame, uv)
    ok = np.flatnonzero(np.isfinite(target[:, 0]))[:300]
    assert len(ok) > 100
    gaps = []
    for i in ok:  # the depth map's point at the target's own pixel (the 4-px raster cell it was stored in)
        f = by_name[ts.names[frame[i]].removesuffix(".color.png")]
        world = backproject_depth(scene.load_depth(f), scene.K, f.world_from_cam)
        u, v = np.clip(uv[i].astype(int), 0, [159, 119])
        if np.isfinite(world[v, u]).all():
            gaps.append(np.linalg.norm(world[v, u] - target[i]))
    assert np.median(gaps) < 0.03, np.median(gaps)  # cm-level on a 4 m room: a raster cell's depth spread
    r = training.train(tmp_path / "room", tmp_path / "m.pt", minutes=None, iterations=10, **FAST)
    meta = read_model_payload(r.model_path)["meta"]
    assert r.supervision == "sfm" and meta["training"]["triangulation_s"] > 0 and "cameras" not in meta
