"""Whether keyframes refine or only check (sceneloc/training/consistency.py), and the "check" queries it leads to."""
import math

import numpy as np
import pytest

from sceneloc.files import write_payload
from sceneloc.geometry import pose_error
from sceneloc.localization.localizer import Localizer
from sceneloc.network.model_file import describe_model, load_model, read_model_payload
from sceneloc.scenes.sevenscenes import load_scene
from sceneloc.training.consistency import KEYFRAMES_WORSE, MIN_MEASURED, decide


def _errors(t_m: float, n: int = 20) -> np.ndarray:
    """n errors spread evenly up to t_m (and as many tenths of a degree)."""
    t = np.linspace(t_m / n, t_m, n)
    return np.c_[t, np.radians(10 * t)]


def test_keyframes_refine_unless_clearly_less_precise_than_the_network():
    # tum_fr1_rpy's figures: keyframes 4.4 cm apart at the 90th percentile, the network 1.9 cm from them
    c = decide(_errors(0.044), _errors(0.019))
    assert not c.refine and c.keyframes_p90_t == pytest.approx(np.percentile(np.linspace(0.0022, 0.044, 20), 90))
    assert c.keyframes_measured == c.network_measured == 20
    # the medians the auto stop widens its bound by: 20 errors of 2.2 to 44 mm (and 10x as many tenths of a degree)
    t = np.linspace(0.0022, 0.044, 20)
    assert c.keyframes_median_t == pytest.approx(np.median(t))
    assert c.keyframes_median_r_deg == pytest.approx(math.degrees(np.median(np.radians(10 * t))))
    assert "keyframes_median_r_deg" in c.to_meta()
    # the default room's: keyframes 3 mm, the network metres off
    assert decide(_errors(0.003), _errors(1.0)).refine
    # within the margin the keyframes keep refining
    assert decide(_errors(0.99 * KEYFRAMES_WORSE * 0.02), _errors(0.02)).refine
    # failed measurements do not count, and too few measured is no evidence against the keyframes
    few = _errors(0.05, MIN_MEASURED - 1)
    assert decide(np.r_[few, np.full((30, 2), np.inf)], _errors(0.01)).refine
    assert decide(_errors(0.05), np.full((20, 2), np.inf)).refine


def _model_with_consistency(src, dst, refine):
    payload = read_model_payload(src)
    payload["meta"].setdefault("keyframes", {})["consistency"] = None if refine is None else {"refine": refine}
    write_payload(dst, payload)
    return dst


def test_auto_follows_the_training_measurement(kf_model, tmp_path):
    for refine, expected in ((True, "keyframes"), (False, "check"), (None, "keyframes")):
        path = _model_with_consistency(kf_model, tmp_path / f"{refine}.pt", refine)
        assert Localizer(path, "cpu").refine == expected
        assert Localizer(path, "cpu", refine="keyframes").refine == "keyframes"  # an explicit choice stands
        assert Localizer(path, "cpu", refine="none").refine == "none"


def test_check_takes_the_keyframes_pose_only_where_the_network_finds_none(kf_scene, kf_model):
    """kf_model's network is untrained, so every pose it gives under "check" is the keyframes' stand-in: found by
    descriptor, within centimetres of the ground truth; with the trust rules on, the network's cells do not
    back it, so it is refused."""
    scene = load_scene(kf_scene)
    loose = Localizer(kf_model, "cpu", refine="check", trust=False)
    strict = Localizer(kf_model, "cpu", refine="check")
    errors = []
    for f in scene.test[::4]:
        r = loose.localize(scene.load_color(f), K=scene.K)
        assert r.ok and r.refinement == "keyframes" and r.keyframe_mode == "retrieval", (f.name, r.reason)
        errors.append(pose_error(r.cam_from_world, f.cam_from_world)[0])
        s = strict.localize(scene.load_color(f), K=scene.K)
        assert not s.ok and "unconfirmed" in s.reason, (f.name, s.reason)
    assert max(errors) < 0.02, errors


def test_trained_model_records_it_and_check_keeps_the_network_pose(kf_scene, trained_kf_model):
    """The trainer measures a synthetic room's keyframes (exact poses) as far more precise than its network, so
    they refine; forced to "check", the pose of every ok query is the network's own (as with refine none)."""
    c = describe_model(trained_kf_model)["keyframes"]["consistency"]
    assert c["refine"] is True and c["keyframes_measured"] >= MIN_MEASURED and c["network_measured"] >= MIN_MEASURED
    assert c["keyframes_p90_t"] < 0.01 and c["keyframes_p90_t"] < c["network_p90_t"], c
    assert Localizer(trained_kf_model, "cpu").refine == "keyframes"
    scene = load_scene(kf_scene)
    # without the trust rules: this briefly trained network's own poses are centimetres off, which the keyframes'
    # check would refuse, and the comparison is of the poses themselves
    check = Localizer(trained_kf_model, "cpu", refine="check", trust=False)
    alone = Localizer(trained_kf_model, "cpu", refine="none", trust=False)
    compared = 0
    for f in scene.train:  # the views it trained on (on the test lap this network alone finds few poses)
        a, b = check.localize(scene.load_color(f), K=scene.K), alone.localize(scene.load_color(f), K=scene.K)
        assert a.ok == b.ok or a.refinement == "keyframes", (f.name, a.reason, b.reason)
        if a.ok and b.ok:
            dt, dr = pose_error(a.cam_from_world, b.cam_from_world)
            assert dt < 1e-6 and math.degrees(dr) < 1e-4
            compared += 1
    assert compared >= 3, compared  # 8 of 40 here (AMD EPYC, bf16); weights differ on other CPUs
    load_model(trained_kf_model)  # the file with its new record still loads
