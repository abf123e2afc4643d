"""Scene selection over a folder of models: the right scene per image, "no scene" for an image of none."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

import sceneloc
from sceneloc.errors import InputError
from sceneloc.geometry import pose_error
from sceneloc.localization.selection import SceneSelector, model_files
from sceneloc.scenes.detect import load_scene
from sceneloc.scenes.synthetic import synth_scene

FAST = dict(crop=64, batch=8, scale=1.0, progress=False, device="cpu")
ROOM = dict(frames=20, train_seqs=2, test_seqs=1, width=160, height=120, progress=False)


@pytest.fixture(scope="module")
def rooms(tmp_path_factory):
    """Two rooms of other layouts, each with its model in one folder, and a third room no model knows."""
    root = tmp_path_factory.mktemp("sel")
    models = root / "models"
    for name, seed in (("alpha", 11), ("beta", 12)):
        synth_scene(root / "data" / name, seed=seed, **ROOM)
        sceneloc.train(root / "data" / name, models / f"{name}.pt", minutes=None, iterations=400, seed=0, **FAST)
    synth_scene(root / "unknown", seed=13, **ROOM)
    return root


def test_model_files(tmp_path):
    with pytest.raises(InputError, match="no model files"):
        model_files(tmp_path)
    (tmp_path / "a.pt.ckpt").write_bytes(b"x")
    with pytest.raises(InputError, match="no model files"):
        model_files(tmp_path)
    with pytest.raises(InputError, match="no such folder"):
        model_files(tmp_path / "nope")


@pytest.mark.slow
def test_each_image_goes_to_its_scene_and_an_unknown_room_to_none(rooms):
    selector = SceneSelector(rooms / "models", top_k=2, device="cpu")
    assert selector.scenes == ["alpha", "beta"]
    # Training views, which are every model's keyframes here (40 views, fewer than 75): the test is about choosing
    # the scene. Views the keyframes lack do not work at 160x120 with a 400-step model (ORB's 31-px patches; 2 of 20
    # picked when 10 of the 40 views were keyframes), and 320x240 rooms would cost the suite minutes.
    outcomes = []  # (true scene, picked scene, position error in m or None)
    for name in ("alpha", "beta"):
        scene = load_scene(rooms / "data" / name)
        queries = scene.train[::5]
        for f in queries:
            s = selector.localize(f.color_path, query=None, name=f.name)
            assert len(s.candidates) == 2 and {c["scene"] for c in s.candidates} == {"alpha", "beta"}
            if s.scene is not None:  # a picked scene carries its verified pose
                assert s.result.ok and s.result.cam_from_world is not None, (f.name, s.scene, s.result.reason)
            err = pose_error(s.result.cam_from_world, f.cam_from_world)[0] if s.scene is not None else None
            outcomes.append((name, s.scene, err))
    picked = [o for o in outcomes if o[1] is not None]
    assert len(picked) >= 0.8 * len(outcomes), outcomes
    assert all(true == got for true, got, _ in picked), outcomes  # never the other room
    assert all(err < 0.1 for _, _, err in picked), outcomes
    unknown = load_scene(rooms / "unknown")
    results = [selector.localize(f.color_path) for f in unknown.test[::4]]
    nones = [r for r in results if r.scene is None]
    assert len(nones) >= 0.8 * len(results), [r.scene for r in results]
    assert all(r.result.status == "failed" and r.result.reason.startswith("no scene") for r in nones)


@pytest.mark.slow
def test_cli_reports_the_scene(rooms, tmp_path):
    frames = [str(p) for p in sorted((rooms / "data" / "beta" / "seq-01").glob("*.color.png"))[::8]]
    out = tmp_path / "poses.json"
    r = subprocess.run([sys.executable, "-m", "sceneloc", "localize", str(rooms / "models"), *frames, "--out", str(out),
                        "--device", "cpu"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    d = json.loads(out.read_text())
    assert d["scenes"] == ["alpha", "beta"] and d["images"] == 3
    assert all(x["scene"] in ("beta", None) for x in d["results"]) and any(x["scene"] == "beta" for x in d["results"])
    txt = tmp_path / "poses.txt"
    r = subprocess.run([sys.executable, "-m", "sceneloc", "localize", str(rooms / "models"), *frames, "--out", str(txt),
                        "--device", "cpu"], capture_output=True, text=True)
    assert r.returncode == 0 and all(line.split()[-1] == "beta" for line in txt.read_text().splitlines())


def test_scenes_are_ranked_by_the_same_evidence():
    """A keyframe pose with many corner inliers but few agreeing network cells loses to a network pose that more
    of its scene's cells agree with: both are weighed by the share of network cells that agree."""
    from sceneloc.localization.localizer import LocalizationResult
    from sceneloc.localization.selection import _score

    kf = LocalizationResult("q", "ok", refinement="keyframes", keyframe_inliers=900, inliers=40, points=1200,
                            network_agreement=60)
    net = LocalizationResult("q", "ok", inliers=400, points=1200, network_agreement=400)
    assert _score(net) > _score(kf)
    assert _score(LocalizationResult("q", "failed")) == 0.0


def test_the_best_supported_verified_pose_wins_and_none_without_one():
    """Among the top-ranked scenes the one whose verified pose the largest share of its network cells agree with
    is picked, whatever the descriptor order; a failed pose never is; with none verified, "no scene"."""
    import numpy as np

    from sceneloc.localization.localizer import LocalizationResult

    class Stub:
        def __init__(self, result):
            self.result = result

        def localize(self, image, K=None, name=None, query=None):
            return self.result

    def ok(agreement):
        return LocalizationResult("q", "ok", inliers=agreement, points=1200, network_agreement=agreement,
                                  cam_from_world=np.eye(4))

    failed = LocalizationResult("q", "failed", "unconfirmed: too few")
    selector = SceneSelector.__new__(SceneSelector)  # the choice alone: no models to load
    selector.localizers = {"c": Stub(failed), "a": Stub(ok(300)), "b": Stub(ok(600))}
    selector.rank = lambda image, name=None, query=None: ([("c", 0.9), ("a", 0.8), ("b", 0.7)], {})
    selector.top_k = 3
    s = selector.localize(np.zeros((8, 8, 3), np.uint8), name="q")
    assert s.scene == "b" and s.result.network_agreement == 600
    assert [c["scene"] for c in s.candidates] == ["c", "a", "b"] and s.candidates[0]["status"] == "failed"
    selector.top_k = 2  # "b" is not tried
    assert selector.localize(np.zeros((8, 8, 3), np.uint8), name="q").scene == "a"
    selector.localizers = {"c": Stub(failed), "a": Stub(failed), "b": Stub(failed)}
    s = selector.localize(np.zeros((8, 8, 3), np.uint8), name="q")
    assert s.scene is None and s.result.reason.startswith("no scene") and "c: unconfirmed" in s.result.reason
