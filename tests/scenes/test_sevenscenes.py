import shutil

import numpy as np
import pytest

from sceneloc.errors import InputError
from sceneloc.geometry import is_rigid
from sceneloc.scenes.sevenscenes import list_scenes, load_scene


def test_reads_real_stairs_sample(stairs_sample):
    scene = load_scene(stairs_sample)
    assert (scene.width, scene.height) == (640, 480)
    assert scene.K[0, 0] == 525 and scene.K[0, 2] == 320 and scene.K[1, 2] == 240
    assert len(scene.train) == 6 and len(scene.test) == 6
    assert {f.name.split("/")[0] for f in scene.train} == {"seq-02", "seq-03"}
    assert {f.name.split("/")[0] for f in scene.test} == {"seq-01", "seq-04"}
    f = scene.train[0]
    assert f.color_path.suffix == ".jpg" and is_rigid(f.world_from_cam)
    raw = np.loadtxt(f.color_path.with_name(f.color_path.name.replace("color.jpg", "pose.txt")))
    assert np.allclose(f.world_from_cam, raw, atol=1e-4)
    assert not scene.depth_registered
    depth = scene.load_depth(f)
    assert depth.shape == (480, 640)
    valid = depth[depth > 0]
    assert 0.3 < np.median(valid) < 5.0  # metres; stairs are seen from about 1-3 m
    rgb = scene.load_color(f)
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8


def test_dataset_root_lists_scenes(tmp_path, stairs_sample):
    shutil.copytree(stairs_sample, tmp_path / "stairs")
    shutil.copytree(stairs_sample, tmp_path / "stairs2")
    assert [p.name for p in list_scenes(tmp_path)] == ["stairs", "stairs2"]


@pytest.fixture()
def scene_copy(tmp_path, stairs_sample):
    dst = tmp_path / "stairs"
    shutil.copytree(stairs_sample, dst)
    for p in dst.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    return dst


def test_missing_pose_is_named(scene_copy):
    (scene_copy / "seq-02" / "frame-000001.pose.txt").unlink()
    with pytest.raises(InputError, match="frame-000001.color.jpg: frame has no pose"):
        load_scene(scene_copy)


def test_non_rigid_pose_is_refused(scene_copy):
    p = scene_copy / "seq-03" / "frame-000000.pose.txt"
    T = np.loadtxt(p)
    T[:3, :3] *= 1.5
    np.savetxt(p, T)
    with pytest.raises(InputError, match="frame-000000.pose.txt: pose is not a rigid"):
        load_scene(scene_copy)


def test_nan_pose_is_refused(scene_copy):
    p = scene_copy / "seq-03" / "frame-000000.pose.txt"
    p.write_text("nan 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(InputError, match="finite 4x4"):
        load_scene(scene_copy)


def test_unreadable_image_is_named(scene_copy):
    (scene_copy / "seq-02" / "frame-000000.color.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(InputError, match="frame-000000.color.jpg: cannot read image"):
        load_scene(scene_copy)


def test_empty_split_and_missing_folder(scene_copy, tmp_path):
    (scene_copy / "TestSplit.txt").write_text("\n")
    with pytest.raises(InputError, match="TestSplit.txt: empty split"):
        load_scene(scene_copy)
    with pytest.raises(InputError, match="no such folder"):
        load_scene(tmp_path / "nope")


def test_split_naming_missing_sequence(scene_copy):
    (scene_copy / "TrainSplit.txt").write_text("sequence2\nsequence9\n")
    with pytest.raises(InputError, match="lists seq-09"):
        load_scene(scene_copy)


def test_intrinsics_file_overrides_default(scene_copy):
    np.savetxt(scene_copy / "intrinsics.txt", np.array([[500, 0, 310], [0, 505, 250], [0, 0, 1.0]]))
    scene = load_scene(scene_copy)
    assert scene.K[0, 0] == 500 and scene.K[1, 1] == 505 and scene.K[1, 2] == 250
