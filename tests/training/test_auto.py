"""``--minutes auto``: cycles, held-out views and why training stops (sceneloc/training/auto.py)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sceneloc.network.model_file import load_model
from sceneloc.training import auto
from sceneloc.training.auto import Validation, cycle_minutes, stop_reason, threshold_t, validation_views
from sceneloc.training.trainer import train


def v(right, right_network, median_t, views=8, minutes=1.0, median_r=0.5, thr=0.05):
    return Validation(minutes, right, right_network, views, median_t, median_r, thr)


def test_cycles_double_the_time_so_far_within_the_cap():
    done, budgets = 0.0, []
    for c in range(6):
        m = cycle_minutes(c, 1.0, 10.0, done)
        budgets.append(m)
        done += m
    assert budgets == [1.0, 1.0, 2.0, 4.0, 2.0, 0.0]  # 1, 2, 4, 8 minutes so far, then the cap of 10


def test_held_out_views_are_few_spread_and_none_in_small_scenes():
    names = [f"v{i:03d}" for i in range(600)]
    held = validation_views(names, 8)
    assert len(held) == 8 and held[0] != names[0] and held[-1] != names[-1]
    idx = [names.index(n) for n in held]
    assert np.ptp(np.diff(idx)) <= 1  # evenly spaced
    assert len(validation_views(names[:30], 8)) == 2  # at most one in 12, at least 2
    assert validation_views(names[:11], 8) == []


def _ring(n: int, radius: float, turns: float = 1.0) -> np.ndarray:
    """cam_from_world of ``n`` cameras on a ring, each looking at the centre."""
    out = []
    for a in np.linspace(0, 2 * np.pi * turns, n, endpoint=False):
        c = radius * np.array([np.cos(a), np.sin(a), 0.0])
        z = -c / np.linalg.norm(c)
        x = np.cross([0.0, 0.0, 1.0], z)
        R = np.stack([x, np.cross(z, x), z])  # rows: camera axes in the world
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, -R @ c
        out.append(T)
    return np.array(out)


def test_video_is_told_from_photos_by_the_step_between_neighbours():
    assert auto.is_video(_ring(600, 1.0), view_distance=1.0)  # 0.6 degrees, 1 cm a step
    assert not auto.is_video(_ring(38, 0.65), view_distance=0.65)  # the dinosaur's ring: 9.5 degrees a step
    assert not auto.is_video(_ring(2, 1.0), view_distance=1.0)


def test_held_out_stretches_of_a_video_are_whole_and_validate_inside():
    names = [f"f{i:04d}" for i in range(600)]
    validate, stretches = auto.held_out_stretches(names, 8)
    assert len(validate) == 8 and set(validate) <= set(stretches)
    idx = sorted(names.index(n) for n in stretches)
    blocks = np.split(idx, np.nonzero(np.diff(idx) > 1)[0] + 1)
    assert len(blocks) == 2 and all(len(b) == 25 and np.all(np.diff(b) == 1) for b in blocks)  # 600 / 24
    assert abs(np.mean(blocks[0]) - 200) <= 1 and abs(np.mean(blocks[1]) - 400) <= 1
    # every validated view is at least 3 frames from a training frame
    train = sorted(set(range(600)) - set(idx))
    assert min(min(abs(names.index(v) - t) for t in train) for v in validate) >= 3
    assert auto.held_out_stretches(names[:11], 8) == ([], [])


def test_stop_reasons():
    # every held-out view right, with the keyframes and the network alone, well within the thresholds
    assert stop_reason([v(8, 8, 0.005)], 1.0, 10.0).startswith("converged")
    assert "8 with the network alone" in stop_reason([v(8, 8, 0.005)], 1.0, 10.0)
    # the keyframes alone do not make a model converged: the network must be right on every held-out view
    assert stop_reason([v(8, 7, 0.005)], 1.0, 10.0) == ""
    assert stop_reason([v(8, 3, 0.005)], 1.0, 10.0) == ""
    assert stop_reason([v(8, 8, 0.04)], 1.0, 10.0) == ""  # right, but not well within the thresholds
    assert stop_reason([v(6, 4, 0.04), v(7, 5, 0.03)], 2.0, 10.0) == ""  # better: go on
    assert stop_reason([v(7, 5, 0.03), v(7, 5, 0.029)], 4.0, 10.0).startswith("plateau")
    assert stop_reason([v(7, 5, 0.03), v(7, 6, 0.029)], 4.0, 10.0) == ""  # the network still improves
    assert stop_reason([v(7, 5, 0.03), v(7, 6, 0.029)], 10.0, 10.0).startswith("cap")
    # the keyframes right and still, the network alone not yet right on half: no plateau, train on to the cap
    assert stop_reason([v(8, 0, 0.003), v(8, 0, 0.003)], 3.0, 10.0) == ""
    assert stop_reason([v(8, 3, 0.003), v(8, 3, 0.003)], 6.0, 10.0) == ""
    assert stop_reason([v(8, 3, 0.003), v(8, 3, 0.003)], 10.0, 10.0).startswith("cap")
    assert "inf" in stop_reason([v(4, 4, math.inf), v(4, 4, math.inf)], 4.0, 10.0)  # a plateau without a median
    assert stop_reason([v(0, 0, math.inf), v(0, 0, math.inf)], 10.0, 10.0).startswith("cap")
    # tum_fr1_rpy's medians: 2.9 -> 2.2 cm is 24% better but within the 1.4 cm its training poses disagree by
    # (the network on 7 of 8, so that the rule is the plateau's, not the converged one's)
    assert stop_reason([v(8, 7, 0.029), v(8, 7, 0.022)], 3.0, 10.0) == ""
    assert stop_reason([v(8, 7, 0.029), v(8, 7, 0.022)], 3.0, 10.0, noise_t=0.014).startswith("plateau")
    assert stop_reason([v(8, 7, 0.039), v(8, 7, 0.022)], 3.0, 10.0, noise_t=0.014) == ""  # beyond the noise
    # tum_fr1_rpy's first cycle, 2.6 cm / 1.65 deg against poses 1.36 cm / 0.86 deg apart: within 1.5 cm / 1.5 deg
    # of them, so converged; without the noise, or with one that does not cover it, not
    tum = v(8, 8, 0.026, median_r=1.65)
    assert stop_reason([tum], 1.5, 10.0, noise_t=0.0136, noise_r_deg=0.86).startswith("converged")
    assert stop_reason([tum], 1.5, 10.0) == ""
    assert stop_reason([tum], 1.5, 10.0, noise_t=0.0136, noise_r_deg=0.1) == ""  # the rotation is beyond it
    assert stop_reason([tum], 1.5, 10.0, noise_t=0.005, noise_r_deg=0.86) == ""  # the translation is
    assert stop_reason([v(8, 7, 0.026, median_r=1.65)], 1.5, 10.0, noise_t=0.0136, noise_r_deg=0.86) == ""


def test_threshold_is_metric_or_a_share_of_the_camera_spread():
    world_from_cam = np.repeat(np.eye(4)[None], 4, 0)
    world_from_cam[:, 0, 3] = [-2.0, -2.0, 2.0, 2.0]  # RMS distance 2 from the mean
    assert threshold_t(True, world_from_cam) == auto.RIGHT_T_M
    assert threshold_t(False, world_from_cam) == pytest.approx(0.02)
    # an object seen from 0.65 m: 5% of that; a room seen from 1.5 m keeps 5 cm
    assert threshold_t(True, world_from_cam, view_distance=0.65) == pytest.approx(0.0325)
    assert threshold_t(True, world_from_cam, view_distance=1.5) == auto.RIGHT_T_M


@pytest.mark.slow
def test_auto_holds_views_out_validates_and_says_why_it_stopped(tmp_path, monkeypatch):
    from sceneloc.scenes.synthetic import synth_scene
    from sceneloc.training import trainer

    scene = synth_scene(tmp_path / "room", frames=40, train_seqs=2, test_seqs=1, width=160, height=120, seed=3,
                        progress=False)
    out = tmp_path / "out"
    out.mkdir()
    model = out / "m.pt"
    seen = []

    def validate(trial, *args):  # what the output folder holds while a cycle is validated
        seen.append(sorted(p.name for p in out.iterdir()))
        return auto.validate(trial, *args)

    monkeypatch.setattr(trainer, "validate", validate)
    r = train(scene, model, minutes="auto", first_minutes=0.05, max_minutes=0.1, device="cpu", crop=64, scale=1.0,
              progress=False, keyframes=10)
    # validation runs on the model in memory: no file beside the model and its checkpoint, then the model alone
    assert seen and all(set(names) <= {"m.pt.ckpt"} for names in seen), seen
    assert sorted(p.name for p in out.iterdir()) == ["m.pt"]
    assert r.stop  # converged, a plateau or the cap, said in words
    assert len(r.held_out) == 6  # one in 12 of 80 views
    meta = load_model(model).meta
    a = meta["training"]["auto"]
    assert a["held_out"] == r.held_out and a["stop"] == r.stop
    assert 1 <= len(a["validation"]) <= 2 and sum(a["cycle_minutes"]) <= 0.1 + 1e-9
    assert all(0 <= x["right"] <= x["views"] == 6 for x in a["validation"])
    kf = load_model(model).keyframes
    assert kf is not None and not set(kf.names) & set(r.held_out)  # held out of the keyframes too
    assert meta["training"]["frames"] == 80 - 6


def test_the_first_cycle_is_longer_without_native_bf16():
    """Without fast bf16 an end-to-end step costs about 4.5x as much: 4 minutes first, not 1.5; a value given stays."""
    from sceneloc.training.config import TrainConfig, fill_speed_defaults

    assert fill_speed_defaults(TrainConfig(), fast=True).first_minutes == 1.5
    slow = fill_speed_defaults(TrainConfig(), fast=False)
    assert slow.first_minutes == 4.0 and slow.buffer_passes == 1
    assert fill_speed_defaults(TrainConfig(first_minutes=0.5, buffer_passes=2), fast=False).first_minutes == 0.5
    assert cycle_minutes(0, slow.first_minutes, 10.0, 0.0) == 4.0 and cycle_minutes(1, 4.0, 10.0, 4.0) == 4.0
