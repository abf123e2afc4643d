"""One detector for the three layouts; `sceneloc synth --layout` and `sceneloc info` on each, and on a mixed root."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from sceneloc.errors import InputError
from sceneloc.scenes.detect import describe_layouts, list_scenes, load_scene, scene_layout
from sceneloc.scenes.synthetic import make_room, synth_scene

TINY = dict(frames=6, train_seqs=1, test_seqs=1, width=64, height=48, progress=False, workers=1)


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    root = tmp_path_factory.mktemp("mixed")
    for layout in ("7scenes", "cambridge", "12scenes"):
        synth_scene(root / f"room_{layout}", seed=4, layout=layout, **TINY)
    (root / "notes").mkdir()  # not a scene: ignored
    return root


def test_each_layout_is_detected_and_reads_to_the_same_poses(mixed):
    assert describe_layouts(mixed) == {"room_12scenes": "12scenes", "room_7scenes": "7scenes",
                                       "room_cambridge": "cambridge"}
    ref = load_scene(mixed / "room_7scenes")
    for layout in ("cambridge", "12scenes"):
        scene = load_scene(mixed / f"room_{layout}")
        assert len(scene.train) == len(ref.train) == 6 and len(scene.test) == len(ref.test) == 6
        for a, b in zip(sorted(scene.train + scene.test, key=lambda f: tuple(f.world_from_cam[:3, 3])),
                        sorted(ref.train + ref.test, key=lambda f: tuple(f.world_from_cam[:3, 3]))):
            np.testing.assert_allclose(a.world_from_cam, b.world_from_cam, atol=1e-6)
    assert not load_scene(mixed / "room_cambridge").train_has_depth
    assert load_scene(mixed / "room_12scenes").train_has_depth
    assert json.loads((mixed / "room_cambridge" / "synth.json").read_text())["layout"] == "cambridge"


def test_not_a_scene(tmp_path):
    assert scene_layout(tmp_path) is None
    with pytest.raises(InputError, match="not a scene folder"):
        load_scene(tmp_path)
    with pytest.raises(InputError, match="nor a folder of scenes"):
        list_scenes(tmp_path)


def test_sceneloc_info_on_a_mixed_dataset_root(mixed):
    r = subprocess.run([sys.executable, "-m", "sceneloc", "info", str(mixed), "--json"], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert {k: v["layout"] for k, v in d["scenes"].items()} == describe_layouts(mixed)
    assert d["scenes"]["room_12scenes"]["depth_registered"] is False  # depth at half the colour size


def test_texture_seed_keeps_the_layout_and_changes_the_textures():
    a, b, c = make_room(5), make_room(5, texture_seed=1), make_room(6)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    assert a.atlas.shape == b.atlas.shape and np.abs(a.atlas - b.atlas).mean() > 0.05
    assert a.mesh.vertices.shape != c.mesh.vertices.shape or not np.allclose(a.mesh.vertices, c.mesh.vertices)
