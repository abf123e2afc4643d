"""Tracking (sceneloc/localization/tracking.py) and motion priors in the localizer: the prediction, the keyframe
path that skips RANSAC and retrieval, the network path that skips RANSAC, and the fallback where a prior disagrees."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sceneloc.cli.main import main as cli_main
from sceneloc.geometry import intrinsics_matrix, invert_rigid, make_rigid, pose_error
from sceneloc.localization.localizer import LocalizationResult, Localizer
from sceneloc.localization.queries import gather_queries
from sceneloc.localization.tracking import MAX_MISSES, Track, localize_sequence
from sceneloc.scenes.sevenscenes import load_scene
from sceneloc.scenes.synthetic import make_room, make_trajectory, render


def _moved(cam_from_world: np.ndarray, t_m: float, deg: float, axis=(0.6, -0.8, 0.0)) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.radians(deg) * np.asarray(axis, float))
    return make_rigid(R, np.array([t_m, -t_m, t_m]) / np.sqrt(3)) @ cam_from_world


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> tuple[Path, list[np.ndarray]]:
    """(folder, cam_from_world of each frame): the first 12 frames of kf_scene's seq-01 lap rendered 10x as densely
    (200 frames a lap instead of 20: about 2 degrees apart, like video; kf_scene's own frames are 20 cm apart)."""
    room = make_room(1)  # kf_scene's room (seed 1) and its first sequence's lap (seed 1 * 1000 + 1)
    K = intrinsics_matrix(262.5, 262.5, 160.0, 120.0)
    folder = tmp_path_factory.mktemp("video")
    cam_from_world = [invert_rigid(p) for p in make_trajectory(1001, 200, room)[:12]]
    for i, T in enumerate(cam_from_world):
        rgb, _ = render(room, K, T, 320, 240)
        cv2.imwrite(str(folder / f"frame-{i:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return folder, cam_from_world


def _ok(cam_from_world, fallback=False) -> LocalizationResult:
    return LocalizationResult("f", "ok", cam_from_world=cam_from_world, fallback=fallback)


def test_track_predicts_constant_velocity_and_forgets_after_misses():
    T0 = make_rigid(cv2.Rodrigues(np.array([0.1, 0.2, 0.3]))[0], np.array([0.5, -0.2, 1.0]))
    step = make_rigid(cv2.Rodrigues(np.array([0.0, 0.02, 0.0]))[0], np.array([0.01, 0.0, 0.03]))
    track = Track()
    assert track.predict() is None
    track.update(_ok(T0))
    assert np.allclose(track.predict(), T0)  # one pose: no velocity yet
    track.update(_ok(step @ T0))
    assert np.allclose(track.predict(), step @ step @ T0)  # the same camera motion once more
    track.update(LocalizationResult("f", "failed", "x"))
    assert np.allclose(track.predict(), step @ T0)  # after a miss: the last pose, the gap is unknown
    for _ in range(MAX_MISSES - 1):
        track.update(LocalizationResult("f", "failed", "x"))
    assert track.predict() is None  # lost
    track.update(_ok(T0))
    track.update(_ok(step @ T0, fallback=True))  # relocalized after the prior disagreed: a jump, no velocity
    assert np.allclose(track.predict(), step @ T0)


class _Scripted:
    """A stand-in localizer whose results say fallback or prior_used as scripted, recording the priors given."""

    def __init__(self, outcomes):
        self.outcomes, self.priors = list(outcomes), []

    def localize(self, image, K=None, name=None, query=None, prior_cam_from_world=None):
        self.priors.append(prior_cam_from_world is not None)
        kind = self.outcomes.pop(0)
        return LocalizationResult("f", "ok", cam_from_world=np.eye(4), fallback=kind == "fallback" and
                                  prior_cam_from_world is not None, prior_used=kind == "used" and
                                  prior_cam_from_world is not None)


def test_a_prior_that_keeps_disagreeing_is_tried_less_often():
    # every frame would fall back: after two in a row the prior is skipped 1, 2, 4, ... frames between tries
    loc = _Scripted(["fallback"] * 30)
    track = Track()
    for _ in range(30):
        track.localize(loc, None)
    assert loc.priors[:12] == [False, True, True, False, True, False, False, True, False, False, False, False]
    assert sum(loc.priors) <= 8
    # one good frame makes it try every frame again
    loc = _Scripted(["fallback", "fallback", "fallback", "used", "used", "used"])
    track = Track()
    for _ in range(6):
        track.localize(loc, None)
    assert loc.priors == [False, True, True, False, True, True]


def test_keyframe_model_tracks_a_sequence_from_the_keyframes_near_the_prior(kf_model, video, tmp_path):
    folder, gt = video
    # the tracking mechanics with this briefly trained model's keyframes, before the trust rules (its network does
    # not agree with them yet: sceneloc/localization/trust.py)
    loc = Localizer(kf_model, device="cpu", trust=False)
    queries = gather_queries([str(folder)])
    results = list(localize_sequence(loc, queries))
    assert not results[0].prior_used and not results[0].fallback  # nothing to predict from yet
    tracked = [r for r in results[1:] if r.prior_used]
    assert len(tracked) >= 0.8 * (len(results) - 1), [(r.status, r.reason, r.fallback) for r in results]
    for q, r, T in zip(queries, results, gt):
        assert r.ok, r.reason
        dt, dr = pose_error(r.cam_from_world, T)
        assert dt < 0.01 and np.degrees(dr) < 0.5, (q.name, dt, np.degrees(dr))  # keyframes lifted with depth
        if r.prior_used:
            # the keyframes near the prior gave the pose, and the network's cells were counted against it (the
            # verdict's independent evidence), without RANSAC or retrieval
            assert r.points > 0 and r.time_ms_network > 0 and r.time_ms_ransac == 0 and r.refinement == "keyframes"
            assert r.keyframe_mode == "prior" and not r.fallback

    # the same offline through the CLI
    out = tmp_path / "seq.json"
    assert cli_main(["localize", str(kf_model), str(folder), "--sequence", "--out", str(out),
                     "--device", "cpu"]) == 0
    doc = json.loads(out.read_text())
    trusted = list(localize_sequence(Localizer(kf_model, device="cpu"), gather_queries([str(folder)])))
    assert [r["prior_used"] for r in doc["results"]] == [r.prior_used for r in trusted]
    assert [r["status"] for r in doc["results"]] == [r.status for r in trusted]


def test_a_disagreeing_prior_falls_back_to_full_relocalization(kf_scene, kf_model):
    scene = load_scene(kf_scene)
    loc = Localizer(kf_model, device="cpu")
    f = scene.train[4]
    plain = loc.localize(f.color_path)
    wrong = loc.localize(f.color_path, prior_cam_from_world=_moved(f.cam_from_world, 1.0, 40.0))
    assert wrong.fallback and not wrong.prior_used
    assert wrong.status == plain.status and wrong.keyframe_mode == plain.keyframe_mode
    if plain.ok:  # the same computation as without a prior
        assert np.allclose(wrong.cam_from_world, plain.cam_from_world, atol=1e-9)
    # this untrained network agrees with no keyframe pose, so the verdict refuses a pose from a prior near the truth
    near = loc.localize(f.color_path, prior_cam_from_world=_moved(f.cam_from_world, 0.03, 2.0))
    assert not near.ok and not near.prior_used and near.fallback and "unconfirmed" in near.reason
    # ... which the keyframes near that prior give, before the verdict
    near = Localizer(kf_model, device="cpu", trust=False).localize(
        f.color_path, prior_cam_from_world=_moved(f.cam_from_world, 0.03, 2.0))
    assert near.prior_used and not near.fallback
    dt, dr = pose_error(near.cam_from_world, f.cam_from_world)
    assert dt < 0.01 and np.degrees(dr) < 0.5


def test_network_prior_replaces_ransac(tiny_scene, small_model):
    """Without keyframes the prior is RANSAC's one hypothesis, refined by the same LM and Cauchy steps: near the
    truth it is as good as RANSAC's pose (this coarse model's poses are 5-15 cm off, and which of its cells count
    as inliers depends on where the refinement starts); a wrong prior falls back to RANSAC itself."""
    scene = load_scene(tiny_scene)
    loc = Localizer(small_model, device="cpu", refine="none", trust=False)  # the mechanics, before the trust rules
    for f in scene.train[3::14]:
        plain = loc.localize(f.color_path)
        assert plain.ok, plain.reason
        near = loc.localize(f.color_path, prior_cam_from_world=_moved(f.cam_from_world, 0.03, 2.0))
        assert near.prior_used and not near.fallback and near.ok
        dt, dr = pose_error(near.cam_from_world, f.cam_from_world)
        dt0, dr0 = pose_error(plain.cam_from_world, f.cam_from_world)
        assert dt < dt0 + 0.05 and np.degrees(dr) < np.degrees(dr0) + 5, (dt, dt0, np.degrees(dr), np.degrees(dr0))
        assert near.inliers >= 0.6 * plain.inliers and near.points == plain.points
        wrong = loc.localize(f.color_path, prior_cam_from_world=_moved(f.cam_from_world, 1.0, 60.0))
        assert wrong.fallback and not wrong.prior_used
        assert np.allclose(wrong.cam_from_world, plain.cam_from_world, atol=1e-9)
