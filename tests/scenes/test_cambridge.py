"""The Cambridge Landmarks reader: a synthetic scene written in the layout reads back to its ground truth."""
from __future__ import annotations

import math
import shutil

import cv2
import numpy as np
import pytest
from helpers import load_error, replace_line

from sceneloc.geometry import camera_center, matrix_from_quat_wxyz
from sceneloc.scenes.cambridge import CameraParams, distort_image, load_cambridge, undistort_image, write_cambridge
from sceneloc.scenes.detect import load_scene, scene_layout
from sceneloc.scenes.sevenscenes import load_scene as load_7scenes


@pytest.fixture(scope="module")
def cambridge(tiny_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("cam") / "Landmark"
    write_cambridge(load_7scenes(tiny_scene), out, focal_jitter=0.03, radial=0.15, seed=1)
    return out


def test_file_lines_hold_camera_centre_and_world_to_camera_quaternion(tiny_scene, cambridge):
    """The convention, checked on the written text against the 7-Scenes pose files (camera-to-world)."""
    gt = load_7scenes(tiny_scene)
    line = (cambridge / "dataset_train.txt").read_text().splitlines()[3].split()
    assert line[0] == "seq1/frame00001.png"
    world_from_cam = gt.train[0].world_from_cam
    np.testing.assert_allclose([float(x) for x in line[1:4]], world_from_cam[:3, 3], atol=1e-7)
    np.testing.assert_allclose(matrix_from_quat_wxyz(np.array([float(x) for x in line[4:8]])),
                               world_from_cam[:3, :3].T, atol=1e-7)


def test_a_hand_written_line(tmp_path):
    """A camera at (1, 2, 3), turned 90 degrees about the world z axis (world to camera): the world point one
    metre along world +y from the centre lies on the camera's -x axis."""
    root = tmp_path / "scene"
    (root / "seq1").mkdir(parents=True)
    cv2.imwrite(str(root / "seq1" / "frame00001.png"), np.zeros((8, 8, 3), np.uint8))
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    (root / "dataset_test.txt").write_text(f"h\nh\n\nseq1/frame00001.png 1 2 3 {c} 0 0 {s}\n")
    (root / "reconstruction.nvm").write_text("NVM_V3\n\n1\nseq1/frame00001.jpg 100 1 0 0 0 1 2 3 0 0\n\n0\n")
    scene = load_scene(root)
    cam_from_world = scene.test[0].cam_from_world
    np.testing.assert_allclose(camera_center(cam_from_world), [1, 2, 3], atol=1e-12)
    x_c = cam_from_world[:3, :3] @ np.array([1, 3, 3]) + cam_from_world[:3, 3]
    np.testing.assert_allclose(x_c, [-1, 0, 0], atol=1e-12)
    assert scene.K[0, 0] == 100 and scene.depth_K is None and not scene.train_has_depth


def test_round_trip_poses_split_and_cameras(tiny_scene, cambridge):
    gt = load_7scenes(tiny_scene)
    scene = load_scene(cambridge)
    assert scene_layout(cambridge) == "cambridge" and scene.name == "Landmark"
    assert len(scene.train) == len(gt.train) and len(scene.test) == len(gt.test)
    assert scene.test[0].name == "seq3/frame00001" and scene.train[-1].name == "seq2/frame00030"
    for a, b in zip(scene.train + scene.test, gt.train + gt.test):
        np.testing.assert_allclose(a.world_from_cam, b.world_from_cam, atol=1e-6)
    focals = [c.focal for c in scene.cameras.values()]
    assert scene.K[0, 0] == pytest.approx(np.median(focals)) and max(focals) / min(focals) > 1.01
    assert (scene.width, scene.height) == (gt.width, gt.height)
    assert scene.summary()["layout"] == "cambridge"


def test_images_are_resampled_into_the_common_camera(tiny_scene, cambridge):
    """Each written image has its own focal and radial term; loading undoes both (interior pixels)."""
    gt = load_7scenes(tiny_scene)
    scene = load_scene(cambridge)
    raw_err, err = [], []
    for a, b in zip(scene.train[::10], gt.train[::10]):
        # blurred alike: the comparison is about where things are, not the interpolation's softening
        want = cv2.GaussianBlur(gt.load_color(b), (0, 0), 1.5).astype(float)
        got = cv2.GaussianBlur(scene.load_color(a), (0, 0), 1.5)
        raw = cv2.GaussianBlur(cv2.cvtColor(cv2.imread(str(a.color_path)), cv2.COLOR_BGR2RGB), (0, 0), 1.5)
        inner = (slice(15, -15), slice(20, -20))
        err.append(np.abs(got[inner].astype(float) - want[inner]).mean())
        raw_err.append(np.abs(raw[inner].astype(float) - want[inner]).mean())
    assert np.mean(err) < 0.5 * np.mean(raw_err), (err, raw_err)


def test_distortion_round_trip_in_pixels():
    """distort then undistort moves a sharp dot back to where it was (within a fraction of a pixel)."""
    K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
    img = np.zeros((240, 320, 3), np.uint8)
    img[200:204, 280:284] = 255  # near a corner, where the radial term moves it most
    cam = CameraParams(focal=190.0, radial=0.3)
    d = distort_image(img, cam, K)
    back = undistort_image(d, cam, K)

    def centroid(a):
        w = a[..., 0].astype(float)
        ys, xs = np.mgrid[:a.shape[0], :a.shape[1]]
        return np.array([(w * xs).sum(), (w * ys).sum()]) / w.sum()
    assert np.linalg.norm(centroid(d) - centroid(img)) > 10  # the distortion is visible
    assert np.linalg.norm(centroid(back) - centroid(img)) < 0.3


def test_outlier_positions_are_skipped(cambridge, tmp_path):
    root = tmp_path / "s"
    shutil.copytree(cambridge, root)
    lines = (root / "dataset_train.txt").read_text().splitlines()
    parts = lines[4].split()
    parts[1] = "1e6"
    lines[4] = " ".join(parts)
    (root / "dataset_train.txt").write_text("\n".join(lines) + "\n")
    scene = load_cambridge(root)
    assert scene.skipped == ["seq1/frame00002"] and len(scene.train) == 59


@pytest.mark.parametrize("edit, needle", [
    (lambda r: (r / "reconstruction.nvm").unlink(), "reconstruction.nvm: missing"),
    (lambda r: replace_line(r / "dataset_test.txt", 5, "seq3/frame00002.png 1 2 x 1 0 0 0"), "dataset_test.txt:5: a pose value"),
    (lambda r: replace_line(r / "dataset_test.txt", 4, "seq3/frame00001.png 1 2 3"), "dataset_test.txt:4: expected"),
    (lambda r: replace_line(r / "dataset_test.txt", 4, "seq3/frame00001.png 1 2 3 2 0 0 0"), "dataset_test.txt:4: quaternion"),
    (lambda r: (r / "seq3" / "frame00003.png").unlink(), "dataset_test.txt:6: image seq3/frame00003.png does not exist"),
    (lambda r: replace_line(r / "reconstruction.nvm", 4, "seq1/frame00001.jpg -5 1 0 0 0 1 2 3 0 0"), "reconstruction.nvm:4: focal"),
    (lambda r: replace_line(r / "reconstruction.nvm", 1, "PLY"), "reconstruction.nvm:1: not a VisualSFM"),
])
def test_malformed_files_name_file_and_line(cambridge, tmp_path, edit, needle):
    message = load_error(cambridge, tmp_path, edit)
    assert needle in message and "\n" not in message


@pytest.mark.slow
def test_a_model_trained_on_the_layout_localizes_back_to_ground_truth(tiny_scene, tmp_path):
    """The pose convention end to end: train on the Cambridge copy (no depth: points triangulated from its
    poses), localize its frames, compare with the renderer's ground truth read by the 7-Scenes reader. Training
    views (pinned by the keyframes) rather than test views: a short model at 160x120 verifies few of those, and
    the convention is the question here. 300 steps, not 150: a keyframe pose stands only where the network's cells
    agree with it, and after 150 steps 5-7 of the 10 views did (5 on CI, 6-7 on an AVX2 CPU in fp32), after 300
    8-10 (four seeds)."""
    import sceneloc
    from sceneloc.geometry import pose_error

    root = write_cambridge(load_7scenes(tiny_scene), tmp_path / "Landmark")
    model = tmp_path / "m.pt"
    sceneloc.train(root, model, minutes=None, iterations=300, device="cpu", progress=False, seed=0)
    scene = load_scene(root)
    loc = sceneloc.Localizer(model, device="cpu")
    gt = load_7scenes(tiny_scene)
    dt = []
    for f, g in zip(scene.train[::6], gt.train[::6]):
        r = loc.localize(scene.load_color(f), K=scene.K)
        if r.status == "ok":
            dt.append(pose_error(r.cam_from_world, g.cam_from_world)[0])
    # a mirrored or inverted convention would verify none, or put them metres off
    assert len(dt) >= 6 and np.median(dt) < 0.02 and max(dt) < 0.1, dt
