"""Training views whose poses lie are found from their matches with neighbouring views (sceneloc/training/view_check.py)."""
from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from sceneloc.scenes.sevenscenes import load_scene, read_pose, write_matrix
from sceneloc.scenes.synthetic import synth_scene
from sceneloc.training.sources import load_training_set
from sceneloc.training.trainset import TrainingSet
from sceneloc.training.view_check import check_views, without_views


@pytest.fixture(scope="module")
def check_scene(tmp_path_factory) -> Path:
    """A small synthetic scene at 320x240 (ORB needs some pixels), two training sequences of 40 frames."""
    return synth_scene(tmp_path_factory.mktemp("vc") / "room", frames=40, train_seqs=2, test_seqs=1, width=320,
                       height=240, seed=5, progress=False)


def corrupt(src: Path, dst: Path, kind: str) -> list[str]:
    """A copy of ``src`` in which three training views lie: image (and depth) rotated 180 degrees, the pose moved
    by 30 cm, or the pose turned by 10 degrees. Returns their names."""
    shutil.copytree(src, dst)
    scene = load_scene(dst)
    names = []
    for i in (8, 37, 61):
        f = scene.train[i]
        if kind == "rot180":
            for p in (f.color_path, f.depth_path):
                im = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                cv2.imwrite(str(p), np.ascontiguousarray(im[::-1, ::-1]))
        else:
            pose_path = Path(str(f.color_path).replace(".color.png", ".pose.txt"))
            world_from_cam = read_pose(pose_path)
            if kind == "move30cm":
                world_from_cam[:3, 3] += [0.3, 0.0, 0.0]
            else:
                a = np.radians(10.0)
                turn = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
                world_from_cam[:3, :3] = world_from_cam[:3, :3] @ turn
            write_matrix(pose_path, world_from_cam)
        names.append(f.name)
    return names


@pytest.mark.parametrize("supervision", ["depth", "none"])
def test_a_clean_scene_loses_no_view(check_scene, supervision):
    ts = load_training_set(check_scene, supervision=supervision, scale=1.0, progress=False)
    r = check_views(ts, progress=False)
    assert r.excluded == []
    assert r.judged >= 0.9 * r.views  # the views were judged, not waved through


@pytest.mark.parametrize("kind", ["rot180", "move30cm", "turn10"])
@pytest.mark.parametrize("supervision", ["depth", "none"])
def test_lying_views_are_found(check_scene, tmp_path, kind, supervision):
    liars = corrupt(check_scene, tmp_path / kind, kind)
    ts = load_training_set(tmp_path / kind, supervision=supervision, scale=1.0, progress=False)
    r = check_views(ts, progress=False)
    assert sorted(e["name"] for e in r.excluded) == sorted(liars)
    assert all("fit the given poses" in e["reason"] for e in r.excluded)


def test_without_views_keeps_the_rest_and_their_tracks():
    n, h, w = 4, 8, 8
    ids = np.full((n, 2, 2), -1, np.int32)
    ids[0, 0, 0], ids[1, 0, 0], ids[3, 1, 1] = 0, 0, 1
    ts = TrainingSet(images=[np.full((h, w), i, np.uint8) for i in range(n)], Ks=np.repeat(np.eye(3)[None], n, 0),
                     cam_from_world=np.stack([np.eye(4) + i for i in range(n)]), names=list("abcd"),
                     supervision="sfm", sparse_xyz=np.zeros((n, 2, 2, 3), np.float32), sparse_id=ids,
                     # point 0 seen in views 0, 1, 2; point 1 in views 2, 3
                     tracks={"ptr": np.array([0, 3, 5]), "frame": np.array([0, 1, 2, 2, 3]),
                             "uv": np.arange(10, dtype=np.float32).reshape(5, 2)})
    out = without_views(ts, {"c"})
    assert out.names == ["a", "b", "d"]
    assert [int(im[0, 0]) for im in out.images] == [0, 1, 3]
    assert np.array_equal(out.cam_from_world, ts.cam_from_world[[0, 1, 3]])
    assert out.tracks["ptr"].tolist() == [0, 2, 3]
    assert out.tracks["frame"].tolist() == [0, 1, 2]  # view d is now the third
    assert out.tracks["uv"].tolist() == [[0, 1], [2, 3], [8, 9]]
    assert np.array_equal(out.sparse_id, ids[[0, 1, 3]])
