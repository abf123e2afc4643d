"""Keyframes that cover the training poses, and the memory budget that decides how many views training loads."""
import numpy as np
import pytest

from sceneloc.errors import InputError
from sceneloc.geometry import look_at
from sceneloc.training.coverage import coverage_radius, covering_keyframes, evenly_spaced, greedy_cover
from sceneloc.training.memory import FIXED_BYTES, view_bytes, views_that_fit


def _circle(n: int, radius: float = 1.0, laps: float = 1.0, offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """world_from_cam of n cameras on a circle looking outwards (a lap around a room)."""
    out = []
    for a in np.linspace(0, 2 * np.pi * laps, n, endpoint=False):
        c = np.array([radius * np.cos(a), radius * np.sin(a), 1.5]) + offset
        out.append(look_at(c, c + np.array([np.cos(a), np.sin(a), 0.0])))
    return np.array(out)


def test_every_view_is_within_the_radius_of_a_keyframe():
    w = _circle(600)
    for share in (0.1, 0.18, 0.4):
        idx = greedy_cover(w, 2.0, share)
        assert np.all(coverage_radius(w, idx, 2.0) <= share + 1e-9)
        # the looked-at points 2 m out move 3x as fast as the centres on a 1 m circle: consecutive keyframes
        # are about the radius apart there, so the count follows the circumference of that 3 m circle
        assert abs(len(idx) - 2 * np.pi * 3.0 / (share * 2.0)) <= 0.15 * len(idx) + 2


def test_keyframes_follow_coverage_not_count():
    one = greedy_cover(_circle(600), 2.0)
    laps = greedy_cover(_circle(6000, laps=10), 2.0)  # the same lap ten times: nothing new to cover
    rooms = greedy_cover(np.concatenate([_circle(600, offset=(6.0 * k, 0, 0)) for k in range(4)]), 2.0)
    assert abs(len(laps) - len(one)) <= 2
    assert len(rooms) == 4 * len(one)  # four rooms apart need four times the keyframes


def test_a_cap_widens_the_radius_and_still_covers():
    w = np.concatenate([_circle(600, offset=(6.0 * k, 0, 0)) for k in range(4)])
    idx, share = covering_keyframes(w, 2.0, cap=60)
    assert len(idx) <= 60 and share > 0.18
    assert np.all(coverage_radius(w, idx, 2.0) <= share + 1e-9)
    idx2, share2 = covering_keyframes(w, 2.0, cap=10_000)
    assert share2 == 0.18 and np.all(coverage_radius(w, idx2, 2.0) <= 0.18 + 1e-9)
    assert set(evenly_spaced(len(w), 75)) <= set(idx2)  # the floor's evenly spaced views, then what covers the rest
    assert len(covering_keyframes(w, 2.0, cap=0)[0]) == 0


def test_small_scenes_keep_their_evenly_spaced_keyframes():
    # a camera turning in place covers little ground: coverage alone would keep a handful, the floor keeps 75
    w = _circle(181, radius=0.05)
    idx, _ = covering_keyframes(w, 2.0, cap=1000)
    assert list(idx) == list(evenly_spaced(181, 75))
    assert list(covering_keyframes(w[:30], 2.0, cap=1000)[0]) == list(range(30))
    assert len(covering_keyframes(w, 2.0, cap=20)[0]) == 20


def test_evenly_spaced():
    assert list(evenly_spaced(10, 20)) == list(range(10))
    idx = evenly_spaced(7000, 1500)
    assert len(idx) == 1500 and idx[0] == 0 and idx[-1] == 6999 and np.all(np.diff(idx) >= 4)


def test_views_that_fit_the_budget():
    per_view = view_bytes(320, 240, "depth", 2)
    # the buffer's bf16 features dominate: 1,200 cells x 256 channels x 2 bytes x 2 passes
    assert 1200 * 256 * 2 * 2 < per_view < 2.5e6
    gb = (FIXED_BYTES + 1000 * per_view) / 2**30
    assert views_that_fit("s", 7000, 320, 240, "depth", 2, gb) == 1000
    assert views_that_fit("s", 600, 320, 240, "depth", 2, gb) == 600
    assert views_that_fit("s", 7000, 320, 240, "depth", 1, gb) > 1500  # one pass: about twice the views
    with pytest.raises(InputError, match=r"^s: training at 320x240 needs at least .* GB .*--memory-gb"):
        views_that_fit("s", 7000, 320, 240, "depth", 2, 0.5)
    with pytest.raises(InputError, match="must be positive"):
        views_that_fit("s", 7000, 320, 240, "depth", 2, 0.0)


def test_training_loads_what_fits_and_keyframes_cover_the_rest(tiny_scene, tmp_path):
    import sceneloc
    from sceneloc.network.model_file import read_model_payload
    from sceneloc.scenes.sevenscenes import load_scene

    scene = load_scene(tiny_scene)
    per_view = view_bytes(160, 120, "depth", 2)  # tiny_scene is 160x120, under the 320 px training width
    r = sceneloc.train(tiny_scene, tmp_path / "m.pt", minutes=None, iterations=4, progress=False, check_views=False,
                       memory_gb=(FIXED_BYTES + 20.5 * per_view) / 2**30, buffer_passes=2)
    assert r.views["in_source"] == len(scene.train) == 60 and r.views["loaded"] == 20
    meta = read_model_payload(tmp_path / "m.pt")["meta"]
    assert meta["training"]["frames"] == 20 and meta["training"]["views"]["loaded"] == 20
    # keyframes are picked from all 60 views' poses: every training pose lies within their radius of one
    from sceneloc.network.model_file import load_model

    kf = load_model(tmp_path / "m.pt").keyframes
    world_from_cam = np.array([f.world_from_cam for f in scene.train])
    names = [f.name for f in scene.train]
    idx = np.array([names.index(n) for n in kf.names])
    share = meta["keyframes"]["cover_share"]
    assert np.all(coverage_radius(world_from_cam, idx, meta["extent"]["view_distance"]) <= share + 1e-6)
    loaded = {names[i] for i in evenly_spaced(60, 20)}
    assert set(kf.names) - loaded  # some keyframes are views that training did not load


def test_a_scene_that_cannot_fit_stops_before_loading(tiny_scene, tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "sceneloc", "train", str(tiny_scene), str(tmp_path / "m.pt"),
                        "--iterations", "2", "--memory-gb", "0.2"], capture_output=True, text=True)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and str(tiny_scene) in lines[0] and "--memory-gb" in lines[0], r.stderr
    assert not (tmp_path / "m.pt").exists()
