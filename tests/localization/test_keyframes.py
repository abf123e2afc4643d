"""Keyframe refinement (sceneloc/localization/keyframes.py, keyframes_build.py): lifted and triangulated ORB points, poses from
them, the model file, the CLI."""
import subprocess
import sys

import numpy as np
import pytest
import torch

from sceneloc.files import write_payload
from sceneloc.geometry import invert_rigid, make_rigid, pose_error, project
from sceneloc.localization.keyframes import refine_pose
from sceneloc.localization.trust import MIN_NETWORK_AGREEMENT
from sceneloc.network.encoders import pretrained_encoder
from sceneloc.network.keyframes import Keyframes, detect, gem, lift
from sceneloc.network.model import fuse_conv_bn, to_network_input
from sceneloc.network.model_file import load_model, read_model_payload, save_model
from sceneloc.network.predict import resize_for_network
from sceneloc.scenes.sevenscenes import load_scene
from sceneloc.training.keyframes import build_keyframes


@pytest.fixture(scope="module")
def encoder():
    enc, _, _ = pretrained_encoder()
    return fuse_conv_bn(enc).eval()


@pytest.fixture(scope="module")
def keyframes(kf_scene, encoder) -> Keyframes:
    scene = load_scene(kf_scene)
    return build_keyframes(kf_scene, encoder, scene.K, max_keyframes=20, progress=False)


def _gray(scene, frame):
    import cv2

    return cv2.cvtColor(scene.load_color(frame), cv2.COLOR_RGB2GRAY)


def _perturbed(cam_from_world: np.ndarray, t_m: float, deg: float) -> np.ndarray:
    import cv2

    R, _ = cv2.Rodrigues(np.radians(deg) * np.array([0.6, -0.8, 0.0]))
    return make_rigid(R, np.array([t_m, -t_m, t_m]) / np.sqrt(3)) @ cam_from_world


def test_lifted_points_land_on_another_view_surface(kf_scene, keyframes):
    """A keyframe's world points, seen from the next training frame, have the depth that view's depth map holds."""
    scene = load_scene(kf_scene)
    assert len(keyframes) == 20 and keyframes.offsets[-1] == len(keyframes.xyz) == len(keyframes.descriptors)
    names = [f.name for f in scene.train]
    checked = 0
    for k, a in enumerate(keyframes.names):
        j = names.index(a) + 1
        if j >= len(names) or names[j].split("/")[0] != a.split("/")[0]:
            continue
        _, xyz = keyframes.features(k)
        fb = scene.train[j]
        uv, z = project(scene.K, fb.cam_from_world, xyz.astype(np.float64))
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < scene.width) & (uv[:, 1] >= 0) & (uv[:, 1] < scene.height)
        d = scene.load_depth(fb)[uv[inside, 1].astype(int), uv[inside, 0].astype(int)]
        seen = d > 0
        # points hidden in the other view lie behind its surface; the visible ones agree with its depth map
        agree = np.abs(d[seen] - z[inside][seen]) < 0.01
        if seen.sum() >= 50:
            assert agree.mean() > 0.7, (a, fb.name, seen.sum(), agree.mean())
            checked += int(agree.sum())
    assert checked > 1000


def test_prior_pose_is_refined_to_millimetres(kf_scene, keyframes):
    scene = load_scene(kf_scene)
    errors = []
    for f in scene.test[::2]:
        prior = _perturbed(f.cam_from_world, 0.04, 1.5)  # a network pose 4 cm and 1.5 deg off
        r = refine_pose(keyframes, _gray(scene, f), scene.K, prior)
        assert r.ok and r.mode == "prior", (f.name, r.reason)
        dt, dr = pose_error(r.cam_from_world, f.cam_from_world)
        assert dt < 0.02 and np.degrees(dr) < 0.5, (f.name, dt, np.degrees(dr))  # keyframes here are far apart
        assert r.num_inliers >= 30 and len(r.keyframes) == 3
        errors.append(dt)
    assert np.median(errors) < 0.005, errors


def test_a_check_matches_the_nearest_keyframe_first(kf_scene, keyframes):
    # a pose that only checks another (precise=False) comes from the one keyframe nearest the prior where that
    # gives a confident pose, else from the three nearest; either within the centimetres a check compares at
    scene = load_scene(kf_scene)
    alone = 0
    for f in scene.test[::2]:
        prior = _perturbed(f.cam_from_world, 0.04, 1.5)
        r = refine_pose(keyframes, _gray(scene, f), scene.K, prior, precise=False)
        assert r.ok and r.mode == "prior", (f.name, r.reason)
        nearest = keyframes.nearest(prior, 3).tolist()
        assert r.keyframes in (nearest[:1], sorted(nearest)), (r.keyframes, nearest)
        alone += r.keyframes == nearest[:1]
        dt, dr = pose_error(r.cam_from_world, f.cam_from_world)
        assert dt < 0.02 and np.degrees(dr) < 1.0, (f.name, dt, np.degrees(dr))
    assert alone >= 1  # this scene's keyframes are far apart, yet the nearest alone serves some frames


def test_gated_matches_reproject_within_the_gate(kf_scene, keyframes):
    """With a prior, every match's point projects within the gate of its corner under that prior, in front of
    the camera; the true pose's matches are mostly right to a few pixels."""
    from sceneloc.localization.keyframes import _matches

    scene = load_scene(kf_scene)
    f = scene.test[3]
    uv, des = detect(_gray(scene, f))
    prior = _perturbed(f.cam_from_world, 0.04, 1.5)
    ids = keyframes.nearest(prior, 3)
    for gate in (10.0, 40.0):
        quv, xyz = _matches(keyframes, ids, uv, des, scene.K, prior, gate)
        proj, z = project(scene.K, prior, xyz)
        assert len(quv) >= 30 and (z > 0).all()
        assert np.linalg.norm(proj - quv, axis=1).max() < gate
    true_proj, _ = project(scene.K, f.cam_from_world, xyz)
    assert np.median(np.linalg.norm(true_proj - quv, axis=1)) < 2.0
    assert len(_matches(keyframes, ids, uv, des, scene.K, prior, 1e-3)[0]) == 0


def test_retrieval_finds_the_pose_without_a_prior(kf_scene, keyframes, encoder):
    scene = load_scene(kf_scene)
    ok = 0
    frames = scene.test[::4]
    for f in frames:
        rgb = scene.load_color(f)
        with torch.no_grad():
            g = gem(encoder(to_network_input(resize_for_network(rgb, scene.K, scene.K))))
        r = refine_pose(keyframes, _gray(scene, f), scene.K, None, g)
        if r.ok:
            assert r.mode == "retrieval"
            dt, dr = pose_error(r.cam_from_world, f.cam_from_world)
            assert dt < 0.01 and np.degrees(dr) < 0.5, (f.name, dt)  # a pose it gives is a right one
            ok += 1
    assert ok >= len(frames) - 1


def test_a_wrong_prior_and_an_unrelated_image_give_no_pose(kf_scene, keyframes):
    scene = load_scene(kf_scene)
    f = scene.test[0]
    far = _perturbed(f.cam_from_world, 1.0, 60.0)  # the prior picks keyframes that do not see this view
    r = refine_pose(keyframes, _gray(scene, f), scene.K, far)
    assert not r.ok or pose_error(r.cam_from_world, f.cam_from_world)[0] < 0.01
    noise = np.random.default_rng(0).integers(0, 256, (scene.height, scene.width), dtype=np.uint8)
    g = np.ones(keyframes.gem.shape[1], np.float32) / np.sqrt(keyframes.gem.shape[1])
    r = refine_pose(keyframes, noise, scene.K, None, g)
    assert not r.ok and "keyframes by descriptor" in r.reason


def test_lift_drops_invalid_depth_and_depth_edges():
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    depth = np.full((100, 100), 2.0, np.float32)
    depth[:, 60:] = 4.0  # a step: points next to it are on an edge
    depth[10:20, 10:20] = 0  # invalid
    uv = np.array([[30.5, 50.5], [59.5, 50.5], [15.5, 15.5], [80.5, 50.5]])
    world_from_cam = make_rigid(np.eye(3), np.array([1.0, 2.0, 3.0]))
    xyz, ok = lift(uv, depth, K, world_from_cam)
    assert ok.tolist() == [True, False, False, True]
    # back through the camera: the same pixel at the depth the map holds
    uv_back, z = project(K, invert_rigid(world_from_cam), xyz[ok])
    assert np.allclose(uv_back, uv[ok]) and np.allclose(z, [2.0, 4.0])


def test_detect_uses_colmap_pixel_centres():
    import cv2

    img = np.zeros((240, 320), np.uint8)
    img[80:160, 120:200] = 255  # pixels 120..199: in COLMAP's convention the square spans x 120..200, centre 160
    uv, des = detect(cv2.GaussianBlur(img, (0, 0), 1.0))
    assert len(uv) == 4 and des.shape == (4, 32)
    # the four corners are symmetric about the square's centre only with the half-pixel shift
    assert np.allclose(uv.mean(0), [160.0, 120.0], atol=0.01), uv


def test_model_file_round_trip_and_damage(tmp_path, keyframes):
    from sceneloc.errors import InputError
    from sceneloc.network.model import SceneCoordNet

    net = SceneCoordNet(encoder_width=8, channels=64, head_hidden=64)
    meta = {"arch": {"encoder_width": 8, "channels": 64, "head_hidden": 64}, "train_size": [320, 240],
            "K": np.eye(3).tolist()}
    path = tmp_path / "m.pt"
    save_model(path, net, meta, keyframes=keyframes)
    back = load_model(path).keyframes
    assert back.names == keyframes.names
    assert np.array_equal(back.descriptors, keyframes.descriptors) and np.array_equal(back.xyz, keyframes.xyz)
    assert np.allclose(back.gem, keyframes.gem, atol=1e-3) and np.array_equal(back.offsets, keyframes.offsets)
    payload = read_model_payload(path)
    payload["keyframes"]["xyz"] = payload["keyframes"]["xyz"][:-5]
    write_payload(tmp_path / "bad.pt", payload)
    with pytest.raises(InputError, match="damaged"):
        load_model(tmp_path / "bad.pt")


def test_model_file_from_before_corner_kinds_is_orb(tmp_path, kf_scene, keyframes):
    """A file written before keyframes named their corner kind loads as ORB, and its queries detect and match
    ORB corners; a file whose descriptors do not fit its kind is damaged."""
    from sceneloc.errors import InputError
    from sceneloc.network.model import SceneCoordNet

    scene = load_scene(kf_scene)
    net = SceneCoordNet(center=(0.0, 0.0, 1.0), scale=2.0, encoder_width=8, channels=64, head_hidden=64).eval()
    meta = {"arch": {"encoder_width": 8, "channels": 64, "head_hidden": 64}, "train_size": [320, 240],
            "K": scene.K.tolist()}
    save_model(tmp_path / "m.pt", net, meta, keyframes=keyframes)
    payload = read_model_payload(tmp_path / "m.pt")
    assert payload["keyframes"].pop("corner_kind") == "orb"
    write_payload(tmp_path / "old.pt", payload)
    old = load_model(tmp_path / "old.pt").keyframes
    assert old.corner_kind == "orb" and old.detector().descriptorSize() == 32
    f = scene.test[2]
    r = refine_pose(old, _gray(scene, f), scene.K, _perturbed(f.cam_from_world, 0.04, 1.5))
    assert r.ok and pose_error(r.cam_from_world, f.cam_from_world)[0] < 0.01
    payload["keyframes"]["corner_kind"] = "sift"  # 32-byte rows are no SIFT descriptors
    write_payload(tmp_path / "bad.pt", payload)
    with pytest.raises(InputError, match="damaged"):
        load_model(tmp_path / "bad.pt")


def test_cli_refine_keyframes_needs_them(tmp_path, kf_scene):
    from sceneloc.network.model import SceneCoordNet

    net = SceneCoordNet(encoder_width=8, channels=64, head_hidden=64)
    scene = load_scene(kf_scene)
    meta = {"arch": {"encoder_width": 8, "channels": 64, "head_hidden": 64}, "train_size": [320, 240],
            "K": scene.K.tolist()}
    save_model(tmp_path / "m.pt", net, meta)
    r = subprocess.run([sys.executable, "-m", "sceneloc", "localize", str(tmp_path / "m.pt"),
                        str(scene.test[0].color_path), "--refine", "keyframes"], capture_output=True, text=True)
    assert r.returncode == 2 and "has no keyframes" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_trained_model_keeps_keyframes_and_localizes_with_them(tmp_path, kf_scene):
    import json

    import sceneloc

    scene = load_scene(kf_scene)
    model = tmp_path / "room.pt"
    sceneloc.train(kf_scene, model, minutes=None, iterations=40, progress=False, keyframes=30)
    meta = read_model_payload(model)["meta"]
    # as many as cover the training poses, at most the 30 asked for
    n = meta["keyframes"]["count"]
    assert 0 < n <= 30 and meta["keyframes"]["points"] > n * 50
    loc = sceneloc.Localizer(model, device="cpu", trust=False)  # the keyframes' own poses, before the trust rules
    assert loc.refine == "keyframes"
    trusted = sceneloc.Localizer(model, device="cpu")
    errors = []
    for f in scene.test[::2]:
        r = loc.localize(f.color_path)
        if r.ok:
            assert r.refinement == "keyframes" and r.keyframe_inliers >= 30 and r.time_ms_keyframes > 0
        errors.append(pose_error(r.cam_from_world, f.cam_from_world)[0] if r.ok else np.inf)
        # with the trust rules, a keyframe pose stands only where the network's cells agree with it
        t = trusted.localize(f.color_path)
        assert t.ok == (r.ok and r.network_agreement >= MIN_NETWORK_AGREEMENT)
        if r.ok and not t.ok:
            assert t.reason.startswith("unconfirmed") and t.cam_from_world is None
    # 40 steps of training give no poses of their own here; the keyframes find most, within millimetres
    assert np.median(errors) < 0.01 and np.mean(np.isfinite(errors)) >= 0.7, errors
    # an image that no keyframe resembles fails, with the network's reason and the keyframes' one
    loc = sceneloc.Localizer(model, device="cpu")
    noise = np.random.default_rng(1).integers(0, 256, (scene.height, scene.width, 3), dtype=np.uint8)
    r = loc.localize(noise, K=scene.K)
    assert not r.ok and r.cam_from_world is None and "keyframes by descriptor" in r.reason
    # a prior too far off for its keyframes: the network's pose is polished and its keyframes tried again
    from sceneloc.localization.localizer import LocalizationResult

    f = scene.test[1]
    rough = LocalizationResult("q", "ok", "", _perturbed(f.cam_from_world, 1.0, 60.0), scene.width, scene.height,
                               scene.K)
    polished = []
    def polish():
        polished.append(_perturbed(f.cam_from_world, 0.04, 1.5))
        rough.cam_from_world = polished[-1]
        return polished[-1]
    assert loc._refine_with_keyframes(rough, scene.load_color(f), None, polish) and len(polished) == 1
    assert rough.keyframe_mode == "prior" and pose_error(rough.cam_from_world, f.cam_from_world)[0] < 0.01
    none = sceneloc.Localizer(model, device="cpu", refine="none")
    r = none.localize(scene.test[0].color_path)
    assert r.refinement == "" and (r.time_ms_keyframes > 0) == r.ok  # the keyframes check an ok network pose
    # ... and contradict a network pose 0.5 m off, not one 1 cm off (the keyframes find the true pose either way)
    from sceneloc.network.predict import predict_query

    assert 0.5 > none._extent.check_max_shift > 0.01
    rgb = scene.load_color(f)
    _, _, gem_c = predict_query(none.model, rgb, scene.K, descriptor=True)
    for t_m, deg, agree in ((0.5, 20.0, False), (0.01, 0.5, True)):
        res = LocalizationResult("q", "ok", "", _perturbed(f.cam_from_world, t_m, deg), scene.width, scene.height,
                                 scene.K)
        verdict = none._check_network_pose(res, rgb, gem_c)
        assert verdict == "" if agree else verdict.startswith("unconfirmed: the keyframes"), verdict
    # the JSON output says how each pose was found
    out = tmp_path / "poses.json"
    res = subprocess.run([sys.executable, "-m", "sceneloc", "localize", str(model), str(scene.test[0].color_path),
                          "--out", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert doc["refine"] == "keyframes" and doc["results"][0]["refinement"] == "keyframes"
    assert doc["results"][0]["keyframe_mode"] in ("prior", "retrieval")
    # a folder that is neither a scene nor a map has no training views: no keyframes
    assert build_keyframes(tmp_path, None, scene.K) is None


@pytest.fixture(scope="module")
def triangulated(kf_scene, encoder) -> Keyframes:
    scene = load_scene(kf_scene)
    return build_keyframes(kf_scene, encoder, scene.K, max_keyframes=20, progress=False, use_depth=False)


def test_triangulated_points_lie_on_the_depth_maps(kf_scene, triangulated):
    """Without depth, corners triangulated from the poses have the depth their keyframe's depth map holds."""
    scene = load_scene(kf_scene)
    assert triangulated.lift == "triangulation" and len(triangulated) == 20
    assert triangulated.offsets[-1] >= 20 * 50, triangulated.offsets[-1]  # a usable share of the corners
    frames = {f.name: f for f in scene.train}
    rel = []
    for k, name in enumerate(triangulated.names):
        f = frames[name]
        _, xyz = triangulated.features(k)
        uv, z = project(scene.K, f.cam_from_world, xyz.astype(np.float64))
        depth = scene.load_depth(f)
        ui = np.clip(uv[:, 0].astype(int), 0, scene.width - 1)
        vi = np.clip(uv[:, 1].astype(int), 0, scene.height - 1)
        d = depth[vi, ui]
        rel.append(np.abs(z - d)[d > 0] / d[d > 0])
    rel = np.concatenate(rel)
    assert np.median(rel) < 0.01 and np.mean(rel < 0.05) > 0.9, (np.median(rel), np.mean(rel < 0.05))


def test_triangulated_keyframes_refine_a_prior(kf_scene, triangulated):
    scene = load_scene(kf_scene)
    errors = []
    for f in scene.test[::2]:
        r = refine_pose(triangulated, _gray(scene, f), scene.K, _perturbed(f.cam_from_world, 0.04, 1.5))
        errors.append(pose_error(r.cam_from_world, f.cam_from_world)[0] if r.ok else np.inf)
    # looser than with depth (5 mm): at 320x240, with keyframes far apart, a triangulated point is a centimetre
    # or so off where a depth map's is exact, and a quarter of the matches or more must agree; still, the prior's
    # 4 cm more than halves in most frames
    assert np.median(errors) < 0.02 and np.mean(np.isfinite(errors)) >= 0.7, errors


def test_training_without_depth_supervision_triangulates(kf_scene, tmp_path):
    import sceneloc

    model = tmp_path / "poses_only.pt"
    sceneloc.train(kf_scene, model, minutes=None, iterations=6, supervision="none", keyframes=10, progress=False)
    payload = read_model_payload(model)
    assert payload["meta"]["keyframes"]["lift"] == "triangulation" and 2 <= payload["meta"]["keyframes"]["count"] <= 10
    assert load_model(model).keyframes.lift == "triangulation"
    assert sceneloc.Localizer(model, device="cpu").refine == "keyframes"


def test_leave_one_out_finds_the_keyframe_whose_pose_is_off(kf_scene, keyframes):
    """Keyframes of exact poses agree with each other to millimetres; one whose stored pose is moved (its points
    with it, as a keyframe with a mistimed motion-capture pose has them) disagrees with its neighbours by about
    that much, and so do neighbours that matched it."""
    import dataclasses

    from sceneloc.localization.keyframes import leave_one_out_errors

    scene = load_scene(kf_scene)
    exact = leave_one_out_errors(keyframes, scene.K, scene.width)
    ok = np.isfinite(exact[:, 0])
    assert ok.sum() >= 15, exact
    assert np.median(exact[ok, 0]) < 0.005 and np.degrees(np.median(exact[ok, 1])) < 0.3, exact[ok]

    bad = 10
    world_from_cam = keyframes.world_from_cam.copy()
    cam_from_world = invert_rigid(world_from_cam[bad])
    moved = _perturbed(cam_from_world, 0.0, 3.0)  # the stored pose turned 3 degrees about the camera
    world_from_cam[bad] = invert_rigid(moved)
    xyz = keyframes.xyz.copy()
    a, b = keyframes.offsets[bad], keyframes.offsets[bad + 1]
    # the points lifted with the wrong pose: the same camera-frame points, put in the world by the moved pose
    cam_pts = (cam_from_world[:3, :3] @ xyz[a:b].T.astype(np.float64)).T + cam_from_world[:3, 3]
    xyz[a:b] = ((world_from_cam[bad][:3, :3] @ cam_pts.T).T + world_from_cam[bad][:3, 3]).astype(np.float32)
    off = dataclasses.replace(keyframes, world_from_cam=world_from_cam, xyz=xyz)
    errors = leave_one_out_errors(off, scene.K, scene.width)
    assert np.isfinite(errors[bad, 0]) and 2.0 < np.degrees(errors[bad, 1]) < 4.0, errors[bad]
    others = [i for i in range(len(off)) if i != bad and np.isfinite(errors[i, 1])]
    assert np.median(np.degrees(errors[others, 1])) < 0.3  # the rest still agree with each other
    sampled = leave_one_out_errors(off, scene.K, scene.width, sample=5)
    assert sampled.shape == (5, 2)
