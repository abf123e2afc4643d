"""Tracking (sceneloc/localization/tracking.py) and motion priors in the localizer: the prediction, the keyframe
path that skips RANSAC and retrieval, the network path that skips RANSAC, and the fallback where a prior disagrees."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sceneloc.cli.main import main as cli_main
from sceneloc.geometry import intrinsics_matrix, invert_rigid, make_rigid, matrix_from_quat_wxyz, pose_error
from sceneloc.localization.localizer import PRIOR_MAX_ROTATION_RAD, LocalizationResult, Localizer
from sceneloc.localization.queries import gather_queries
from sceneloc.localization.tracking import MAX_MISSES, Track, localize_sequence
from sceneloc.localization.trust import MIN_NETWORK_AGREEMENT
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


def test_keyframe_model_tracks_a_sequence_from_the_keyframes_near_the_prior(trained_kf_model, video, tmp_path):
    folder, gt = video
    # the trained model's network agrees with its keyframes: every pose passes the trust rules
    # (sceneloc/localization/trust.py), and the keyframes lifted with depth put it within a centimetre
    loc = Localizer(trained_kf_model, device="cpu")
    queries = gather_queries([str(folder)])
    results = list(localize_sequence(loc, queries))
    assert not results[0].prior_used and not results[0].fallback  # nothing to predict from yet
    tracked = [r for r in results[1:] if r.prior_used]
    assert len(tracked) >= 0.8 * (len(results) - 1), [(r.status, r.reason, r.fallback, r.prior_used) for r in results]
    for q, r, T in zip(queries, results, gt):
        assert r.ok, r.reason
        dt, dr = pose_error(r.cam_from_world, T)
        assert dt < 0.01 and np.degrees(dr) < 0.5, (q.name, dt, np.degrees(dr))
        assert r.network_agreement >= MIN_NETWORK_AGREEMENT, (q.name, r.network_agreement)
        if r.prior_used:
            # the keyframes near the prior gave the pose, and the network's cells were counted against it (the
            # verdict's independent evidence), without RANSAC or retrieval
            assert r.points > 0 and r.time_ms_network > 0 and r.time_ms_ransac == 0 and r.refinement == "keyframes"
            assert r.keyframe_mode == "prior" and not r.fallback

    # the same offline through the CLI: the same poses, the same priors used
    out = tmp_path / "seq.json"
    assert cli_main(["localize", str(trained_kf_model), str(folder), "--sequence", "--out", str(out),
                     "--device", "cpu"]) == 0
    doc = json.loads(out.read_text())
    assert [r["prior_used"] for r in doc["results"]] == [r.prior_used for r in results]
    for rec, T in zip(doc["results"], gt):
        assert rec["status"] == "ok", rec["reason"]
        c = rec["cam_from_world"]
        dt, dr = pose_error(make_rigid(matrix_from_quat_wxyz(np.array(c["quat_wxyz"])), np.array(c["t"])), T)
        assert dt < 0.01 and np.degrees(dr) < 0.5, (rec["image"], dt, np.degrees(dr))


def test_a_disagreeing_prior_falls_back_to_full_relocalization(kf_scene, trained_kf_model):
    scene = load_scene(kf_scene)
    loc = Localizer(trained_kf_model, device="cpu")
    f = scene.train[4]
    plain = loc.localize(f.color_path)
    assert plain.ok, plain.reason
    dt, dr = pose_error(plain.cam_from_world, f.cam_from_world)
    assert dt < 0.01 and np.degrees(dr) < 0.5, (dt, np.degrees(dr))
    wrong = loc.localize(f.color_path, prior_cam_from_world=_moved(f.cam_from_world, 1.0, 40.0))
    assert wrong.fallback and not wrong.prior_used and wrong.ok
    assert wrong.keyframe_mode == plain.keyframe_mode
    assert np.allclose(wrong.cam_from_world, plain.cam_from_world, atol=1e-9)  # the same computation as without
    near = loc.localize(f.color_path, prior_cam_from_world=_moved(f.cam_from_world, 0.03, 2.0))
    assert near.ok and near.prior_used and not near.fallback, near.reason
    dt, dr = pose_error(near.cam_from_world, f.cam_from_world)
    assert dt < 0.01 and np.degrees(dr) < 0.5


def test_an_untrained_network_confirms_no_pose_from_a_prior(kf_scene, kf_model):
    """The keyframes near a prior close to the truth give its pose, but a network that has not learnt the scene
    agrees with none of it: the verdict refuses the pose (sceneloc/localization/trust.py)."""
    f = load_scene(kf_scene).train[4]
    prior = _moved(f.cam_from_world, 0.03, 2.0)
    near = Localizer(kf_model, device="cpu").localize(f.color_path, prior_cam_from_world=prior)
    assert not near.ok and not near.prior_used and near.fallback and "unconfirmed" in near.reason
    # ... which the keyframes near that prior give, before the verdict
    near = Localizer(kf_model, device="cpu", trust=False).localize(f.color_path, prior_cam_from_world=prior)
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


def test_a_wrong_prior_gives_no_pose_of_its_own(kf_scene, trained_kf_model):
    """A prior farther from the truth than a prior's pose may stand from it (PRIOR_MAX_SHIFT_SHARE of the scene,
    PRIOR_MAX_ROTATION_RAD) on the trained keyframe model: no result is ok from the prior (such a pose would be
    wrong), and where the localizer falls back it gives what the image alone gives."""
    scene = load_scene(kf_scene)
    loc = Localizer(trained_kf_model, device="cpu")
    max_shift = loc._extent.prior_max_shift
    offsets = [(max_shift + 0.1, 5.0), (1.0, 40.0), (0.05, np.degrees(PRIOR_MAX_ROTATION_RAD) + 10)]
    fallbacks = 0
    for f in scene.test[::4]:
        plain = loc.localize(f.color_path)
        assert plain.ok, (f.name, plain.reason)  # the comparison below is between poses, not two failures
        for axis in ((0.6, -0.8, 0.0), (0.0, 0.0, 1.0)):
            for t_m, deg in offsets:
                prior = _moved(f.cam_from_world, t_m, deg, axis)
                r = loc.localize(f.color_path, prior_cam_from_world=prior)
                assert not (r.ok and r.prior_used), (f.name, t_m, deg, pose_error(r.cam_from_world, f.cam_from_world))
                if r.fallback:
                    fallbacks += 1
                    assert r.status == plain.status and np.allclose(r.cam_from_world, plain.cam_from_world, atol=1e-9)
                if r.ok:
                    dt, dr = pose_error(r.cam_from_world, f.cam_from_world)
                    assert dt < 0.02 and np.degrees(dr) < 1.0, (f.name, t_m, deg, dt, np.degrees(dr))
    assert fallbacks == 5 * 2 * len(offsets)


def test_a_session_whose_prior_drifts_gets_no_pose_from_it(trained_kf_model, video):
    """The drift of issue 33: a session's prior moved 30 cm / 10 degrees off the camera for a frame. No ok pose may
    come from that prior: each is either full relocalization's or, where the prior stood, within 2 cm of the truth
    (the keyframes found the camera despite the prior)."""
    folder, gt = video
    loc = Localizer(trained_kf_model, device="cpu")
    queries = gather_queries([str(folder)])
    track = Track()
    for q in queries[:4]:
        assert track.localize(loc, q.path, name=q.name, query=q).ok
    assert len(track.history) == 2
    track.history = [_moved(T, 0.3, 10.0) for T in track.history]  # the drift: the prediction 30 cm / 10 deg off
    dt, dr = pose_error(track.predict(), gt[4])
    assert 0.25 < dt < 0.4 and 8 < np.degrees(dr) < 12, (dt, np.degrees(dr))
    first = True
    for q, T in zip(queries[4:], gt[4:]):
        r = track.localize(loc, q.path, name=q.name, query=q)
        if first:
            assert r.prior_used or r.fallback  # the localizer got the drifted prior
            first = False
        if r.ok:
            dt, dr = pose_error(r.cam_from_world, T)
            assert dt < 0.02 and np.degrees(dr) < 1.0, (q.name, r.prior_used, dt, np.degrees(dr))
