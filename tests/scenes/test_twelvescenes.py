"""The 12-Scenes reader: a synthetic scene written in the layout reads back to its ground truth."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
from helpers import load_error, replace_line

from sceneloc.geometry import backproject_depth
from sceneloc.scenes.detect import list_scenes, load_scene, scene_layout
from sceneloc.scenes.sevenscenes import load_scene as load_7scenes
from sceneloc.scenes.twelvescenes import write_twelve


@pytest.fixture(scope="module")
def twelve(tiny_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("twelve") / "apt1_kitchen"
    return write_twelve(load_7scenes(tiny_scene), out, depth_scale=0.5, depth_shift=1000.0)


def test_round_trip_poses_and_the_authors_split(tiny_scene, twelve):
    gt = load_7scenes(tiny_scene)
    scene = load_scene(twelve)
    assert scene_layout(twelve) == "12scenes"
    # the first sequence (frames 0..29) is the test set; the written file puts the test sequence first
    assert [f.name for f in scene.test] == [f"data/frame-{i:06d}" for i in range(30)]
    assert len(scene.train) == 60 and scene.train[0].name == "data/frame-000030"
    for a, b in zip(scene.test + scene.train, gt.test + gt.train):
        np.testing.assert_allclose(a.world_from_cam, b.world_from_cam, atol=1e-6)
    np.testing.assert_allclose(scene.K, gt.K)
    assert scene.depth_size == (80, 60) and not scene.depth_registered and scene.train_has_depth


def test_depth_from_the_smaller_depth_camera_lands_on_the_same_surfaces(tiny_scene, twelve):
    """Depth stored at half resolution with its own intrinsics, re-projected into the colour camera: its
    3D points agree with the original full-resolution depth where both exist."""
    gt = load_7scenes(tiny_scene)
    scene = load_scene(twelve)
    f_gt, f = gt.train[5], scene.train[5]
    d = scene.load_depth(f)
    assert d.shape == (gt.height, gt.width)
    ok = d > 0
    assert 0.15 < ok.mean() < 0.35  # a quarter of the colour pixels get a depth sample
    a = backproject_depth(d, scene.K, f.world_from_cam)[ok]
    b = backproject_depth(gt.load_depth(f_gt), gt.K, f_gt.world_from_cam)[ok]
    good = np.isfinite(b).all(1) & np.isfinite(a).all(1)
    assert np.median(np.linalg.norm(a[good] - b[good], axis=1)) < 0.03


def test_lost_frames_are_skipped_and_a_dataset_root_lists_rooms(twelve, tmp_path):
    root = tmp_path / "12scenes"
    shutil.copytree(twelve, root / "apt1_kitchen")
    (root / "apt1_kitchen" / "data" / "frame-000040.pose.txt").write_text("-inf -inf -inf -inf\n" * 4)
    scene = load_scene(root / "apt1_kitchen")
    assert scene.skipped == ["frame-000040"] and len(scene.train) == 59
    assert [p.name for p in list_scenes(root)] == ["apt1_kitchen"]


@pytest.mark.parametrize("edit, needle", [
    (lambda r: (r / "split.txt").unlink(), "split.txt: missing"),
    (lambda r: replace_line(r / "split.txt", 2, "sequence1 frames=60"), "split.txt:2: expected"),
    (lambda r: replace_line(r / "split.txt", 1, "sequence0 [frames=31]  [start=0 ; end=29]"), "split.txt:1: frames=31"),
    (lambda r: replace_line(r / "info.txt", 8, "m_calibrationColorIntrinsic = 1 0 0"), "info.txt:8: m_calibrationColorIntrinsic must hold 16"),
    (lambda r: replace_line(r / "info.txt", 3, "m_colorWidth = wide"), "info.txt:3: m_colorWidth is not numeric"),
    (lambda r: replace_line(r / "info.txt", 3, "m_colorWidth = 640"), "image is 160x120, info.txt says 640x120"),
    (lambda r: (r / "data" / "frame-000003.pose.txt").unlink(), "frame-000003.color.jpg: frame has no pose"),
])
def test_malformed_files_name_file_and_line(twelve, tmp_path, edit, needle):
    message = load_error(twelve, tmp_path, edit)
    assert needle in message and "\n" not in message
