"""A synthetic building of rooms side by side: one scene, each room's frames where its room is."""
import json

import numpy as np

from sceneloc.scenes.building import ROOM_SPACING_M, room_offsets, synth_building
from sceneloc.scenes.sevenscenes import load_scene


def test_room_offsets_form_a_grid():
    off = room_offsets(5)
    assert off.shape == (5, 3) and np.allclose(off[:, 2], 0)
    assert np.allclose(off[1] - off[0], [ROOM_SPACING_M, 0, 0]) and np.allclose(off[3], [0, ROOM_SPACING_M, 0])
    assert len({tuple(o) for o in off}) == 5


def test_building_frames_lie_in_their_rooms(tmp_path):
    out = synth_building(tmp_path / "b", rooms=2, frames=4, train_seqs=2, test_seqs=1, test_frames=2,
                         width=64, height=48, progress=False)
    scene = load_scene(out)
    assert len(scene.train) == 2 * 2 * 4 and len(scene.test) == 2 * 2
    meta = json.loads((out / "synth.json").read_text())
    extent = 4.0 * 1.07 / 2  # rooms are 4 m wide, jittered by at most 7%
    for frames in (scene.train, scene.test):
        for f in frames:
            k = (int(f.name.split("/")[0].split("-")[1]) - 1) // 3  # seq-01..03: room 0, seq-04..06: room 1
            c = f.world_from_cam[:3, 3] - np.array(meta["room_offsets_m"][k])
            assert np.all(np.abs(c[:2]) < extent), (f.name, c)
            # the frame's depth, back-projected with its moved pose, lands on its own room's walls or inside
            d = scene.load_depth(f)
            v, u = np.nonzero(d > 0)
            rays = np.linalg.inv(scene.K) @ np.stack([u + 0.5, v + 0.5, np.ones_like(u, float)])
            world = (f.world_from_cam[:3, :3] @ (rays * d[v, u])).T + f.world_from_cam[:3, 3]
            local = world - np.array(meta["room_offsets_m"][k])
            assert np.all(np.abs(local[:, :2]) <= extent + 0.02) and local[:, 2].min() > -0.02


def test_more_training_laps_keep_the_test_lap(tmp_path):
    from sceneloc.scenes.synthetic import synth_scene

    base = load_scene(synth_scene(tmp_path / "a", frames=3, width=48, height=32, progress=False))
    more = load_scene(synth_scene(tmp_path / "b", frames=3, train_seqs=4, width=48, height=32, progress=False,
                                  trajectory_seeds=[0, 1, 3, 4, 2]))
    assert len(more.train) == 12 and len(more.test) == 3
    np.testing.assert_allclose([f.world_from_cam for f in more.test], [f.world_from_cam for f in base.test])
    np.testing.assert_allclose([f.world_from_cam for f in more.train[:6]], [f.world_from_cam for f in base.train])
    assert not np.allclose(more.train[6].world_from_cam, base.test[0].world_from_cam)
