"""Keyframes of a photo collection (sceneloc/training/keyframes.py): SIFT corners whose points (the map's, or
triangulated) lie on the rendered surfaces as the other views see them, queries localized with them at another
scale, the model file."""
import json

import cv2
import numpy as np
import pytest
import torch

from sceneloc.geometry import make_rigid, pose_error, project
from sceneloc.localization.keyframes import refine_pose
from sceneloc.localization.localizer import Localizer
from sceneloc.mapping.build import map_images
from sceneloc.network.encoders import pretrained_encoder
from sceneloc.network.keyframes import DESCRIPTOR_BYTES, Keyframes, gem
from sceneloc.network.model import SceneCoordNet, encoder_arch, fuse_conv_bn, to_network_input
from sceneloc.network.model_file import load_model, save_model
from sceneloc.network.predict import resize_for_network
from sceneloc.scenes.sevenscenes import load_scene
from sceneloc.training.keyframes import build_keyframes, on_map_points, training_views


@pytest.fixture(scope="module")
def net() -> tuple[SceneCoordNet, dict]:
    """A network with the shipped encoder and an untrained head, and its arch record: the keyframes' global
    descriptors are the pretrained encoder's, and its own cells find no pose."""
    enc, _, enc_meta = pretrained_encoder()
    arch = {**encoder_arch(enc_meta), "head_hidden": 64}
    torch.manual_seed(0)
    net = SceneCoordNet(center=(0.0, 0.0, 1.0), scale=2.0, **arch).eval()
    net.encoder.load_state_dict(enc.state_dict())
    return net, arch


@pytest.fixture(scope="module")
def encoder(net):
    return fuse_conv_bn(net[0].encoder).eval()


@pytest.fixture(scope="module")
def photo_map(kf_scene, tmp_path_factory):
    """``kf_scene``'s training views as a ``sceneloc map`` folder that counts as a photo collection: triangulated
    from the known poses (quick, and in the scene's metres), with ``poses_from`` dropped from map.json as a map
    of SfM has none."""
    out = tmp_path_factory.mktemp("photos") / "map"
    map_images(kf_scene, out, poses_from=kf_scene, matcher="poses", pose_neighbours=4, max_features=1024,
               progress=False)
    doc = json.loads((out / "map.json").read_text())
    doc["options"]["poses_from"] = None
    (out / "map.json").write_text(json.dumps(doc))
    return out


@pytest.fixture(scope="module")
def sift_keyframes(photo_map, kf_scene, encoder) -> Keyframes:
    return build_keyframes(photo_map, encoder, load_scene(kf_scene).K, max_keyframes=20, progress=False)


def _perturbed(cam_from_world: np.ndarray, t_m: float, deg: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.radians(deg) * np.array([0.6, -0.8, 0.0]))
    return make_rigid(R, np.array([t_m, -t_m, t_m]) / np.sqrt(3)) @ cam_from_world


def _stem(name: str) -> str:
    return name.removesuffix(".color.png")  # map folders name the image files, scenes the frames


def test_photo_collection_gets_sift_keyframes(photo_map, sift_keyframes):
    assert training_views(photo_map, use_depth=False)[1] is True
    kf = sift_keyframes
    # the map's points where a corner sits on one of its view's SfM observations, triangulated elsewhere
    assert kf.corner_kind == "sift" and kf.lift == "map+triangulation" and len(kf) == 20
    assert kf.descriptors.dtype == np.uint8 and kf.descriptors.shape == (kf.offsets[-1], DESCRIPTOR_BYTES["sift"])
    assert kf.offsets[-1] >= 20 * 50, kf.offsets[-1]  # a usable share of the corners has a point


def test_on_map_points_takes_the_nearest_observation_within_half_a_pixel():
    uv = np.array([[10.0, 10.0], [50.0, 50.0], [90.0, 20.0], [30.0, 70.0]])
    map_uv = np.array([[50.3, 49.9], [10.1, 10.2], [90.0, 20.9], [30.0, 70.0], [30.4, 70.0]])
    map_xyz = np.arange(15.0).reshape(5, 3)
    idx, xyz = on_map_points(uv, map_uv, map_xyz)
    # corner 2 is 0.9 px from its nearest observation: another corner, not that one
    assert idx.tolist() == [0, 1, 3] and np.array_equal(xyz, map_xyz[[1, 0, 3]])
    assert len(on_map_points(uv, np.zeros((0, 2)), np.zeros((0, 3)))[0]) == 0


def test_sift_points_land_on_the_surface_other_views_see(kf_scene, sift_keyframes):
    """Each keyframe's points, projected into the training views next to it (not keyframes: every
    other view is one), have the depth those views' rendered depth maps hold where they see them."""
    scene = load_scene(kf_scene)
    names = [f.name for f in scene.train]
    rel = []
    for k, name in enumerate(sift_keyframes.names):
        i = names.index(_stem(name))
        _, xyz = sift_keyframes.features(k)
        for j in (i - 1, i + 1):
            if not 0 <= j < len(names) or names[j].split("/")[0] != names[i].split("/")[0]:
                continue
            f = scene.train[j]
            uv, z = project(scene.K, f.cam_from_world, xyz.astype(np.float64))
            inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < scene.width) & (uv[:, 1] >= 0) & (uv[:, 1] < scene.height)
            d = scene.load_depth(f)[uv[inside, 1].astype(int), uv[inside, 0].astype(int)]
            rel.append((np.abs(d - z[inside]) / d)[d > 0])
    rel = np.concatenate(rel)
    # a few points are hidden in the other view (behind its surface); the rest agree with its depth map
    assert len(rel) > 1000 and np.median(rel) < 0.01 and np.mean(rel < 0.05) > 0.8, (len(rel), np.median(rel))


def test_sift_keyframes_localize_a_smaller_query(kf_scene, sift_keyframes, encoder):
    """Test views taken at 0.6 of the training views' resolution (the scale change between photos of one place):
    near a prior 4 cm and 1.5 degrees off, and without one by the global descriptor, the SIFT keyframes give
    the true pose to millimetres."""
    scene = load_scene(kf_scene)
    K = scene.K.copy()
    K[:2] *= 0.6
    near, retrieved = [], []
    for f in scene.test[::3]:
        rgb = cv2.resize(scene.load_color(f), None, fx=0.6, fy=0.6, interpolation=cv2.INTER_AREA)
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        r = refine_pose(sift_keyframes, gray, K, _perturbed(f.cam_from_world, 0.04, 1.5))
        near.append(pose_error(r.cam_from_world, f.cam_from_world)[0] if r.ok else np.inf)
        with torch.no_grad():
            g = gem(encoder(to_network_input(resize_for_network(rgb, K, scene.K))))
        r = refine_pose(sift_keyframes, gray, K, None, g)
        if r.ok:
            assert r.mode == "retrieval"
        retrieved.append(pose_error(r.cam_from_world, f.cam_from_world)[0] if r.ok else np.inf)
    for errors in (near, retrieved):
        assert np.median(errors) < 0.01 and np.mean(np.asarray(errors) < 0.02) >= 0.7, errors


def test_model_file_keeps_the_corner_kind_and_queries_detect_it(kf_scene, sift_keyframes, net, tmp_path):
    """A model with SIFT keyframes says so in its file, and the localizer matches SIFT corners of the query with
    them (ORB corners could not be matched with SIFT descriptors at all)."""
    scene = load_scene(kf_scene)
    path = tmp_path / "photos.pt"
    net, arch = net
    save_model(path, net, {"arch": arch, "train_size": [scene.width, scene.height], "K": scene.K.tolist()},
               keyframes=sift_keyframes)
    back = load_model(path).keyframes
    assert back.corner_kind == "sift" and np.array_equal(back.descriptors, sift_keyframes.descriptors)
    assert back.detector().descriptorSize() == DESCRIPTOR_BYTES["sift"]
    loc = Localizer(path, device="cpu", trust=False)  # an untrained network: its cells cannot vouch for a pose
    f = scene.test[4]
    r = loc.localize(f.color_path, K=scene.K)
    assert r.ok and r.refinement == "keyframes" and r.keyframe_inliers >= 30, r.reason
    assert pose_error(r.cam_from_world, f.cam_from_world)[0] < 0.01
