"""``sceneloc benchmark``: metrics on hand-made poses, the SIFT baseline, and a tiny end-to-end run whose
report is checked against an independent recomputation from the pose files it wrote."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import sceneloc.mapping.build  # noqa: F401  (the SIFT baseline's map stage: an import error fails, never skips)
from sceneloc.benchmark.metrics import BUCKETS, METRIC_KEYS, accuracy, average, frame_errors, json_safe, summarize
from sceneloc.geometry import invert_rigid, look_at, make_rigid, matrix_from_quat_wxyz
from sceneloc.runtime import cpu_threads


def _rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


def _offset(cam_from_world_gt: np.ndarray, dt_m: float, dr_deg: float) -> np.ndarray:
    """The same camera moved by dt_m (along world x) and turned by dr_deg (about its own z)."""
    world_from_cam = invert_rigid(cam_from_world_gt)
    moved = make_rigid(world_from_cam[:3, :3] @ _rot_z(dr_deg), world_from_cam[:3, 3] + [dt_m, 0, 0])
    return invert_rigid(moved)


# --- metrics ---------------------------------------------------------------------------------------

def test_known_offsets_land_in_the_right_buckets():
    gt = invert_rigid(look_at(np.array([0.3, -0.2, 1.5]), np.array([2.0, 1.0, 1.0])))
    est = [_offset(gt, 0.03, 1.0),   # 3 cm / 1 deg: misses 2cm/2deg, inside 5cm/5deg
           _offset(gt, 0.01, 3.0),   # 1 cm / 3 deg: misses 2cm/2deg on rotation alone
           _offset(gt, 0.005, 0.5),  # inside every bucket
           _offset(gt, 0.07, 9.0),   # only 10cm/10deg
           None]                     # a failure: counts, never within
    t_m, r_deg = frame_errors(est, [gt] * 5)
    np.testing.assert_allclose(t_m[:4], [0.03, 0.01, 0.005, 0.07], atol=1e-9)
    np.testing.assert_allclose(r_deg[:4], [1.0, 3.0, 0.5, 9.0], atol=1e-6)
    assert math.isinf(t_m[4]) and math.isinf(r_deg[4])
    s = summarize(t_m, r_deg, [10, 20, 30, 40, 50], build_s=12.5, map_bytes=1000)
    assert set(s) == set(METRIC_KEYS)
    assert s["frames"] == 5 and s["localized"] == 4
    assert s["acc_2cm_2deg"] == pytest.approx(1 / 5)
    assert s["acc_5cm_5deg"] == pytest.approx(3 / 5)
    assert s["acc_10cm_10deg"] == pytest.approx(4 / 5)
    assert s["median_t_m"] == pytest.approx(0.03) and s["median_r_deg"] == pytest.approx(3.0)
    assert s["query_ms_median"] == 30 and s["query_ms_p90"] == pytest.approx(46)


def test_failures_push_the_median_to_infinity_and_json_to_null():
    gt = np.eye(4)
    t_m, r_deg = frame_errors([None, None, _offset(gt, 0.01, 1.0)], [gt] * 3)
    s = summarize(t_m, r_deg, [1, 1, 1], None, None)
    assert s["acc_10cm_10deg"] == pytest.approx(1 / 3) and math.isinf(s["median_t_m"])
    safe = json_safe(s)
    assert safe["median_t_m"] is None and safe["build_s"] is None
    json.dumps(safe, allow_nan=False)  # strict JSON
    assert accuracy(np.array([]), np.array([]), 1, 1) == 0.0


def test_a_non_finite_estimate_is_a_failure():
    gt = np.eye(4)
    bad = np.full((4, 4), np.nan)
    t_m, _ = frame_errors([bad], [gt])
    assert math.isinf(t_m[0])


def test_average_over_scenes():
    a = {k: 1.0 for k in METRIC_KEYS}
    b = {k: 3.0 for k in METRIC_KEYS}
    b["median_t_m"] = math.inf
    b["build_s"] = None
    avg = average([a, b])
    assert avg["acc_5cm_5deg"] == 2.0 and math.isinf(avg["median_t_m"]) and avg["build_s"] is None


def test_plot_helpers():
    from sceneloc.benchmark.plots import cumulative_plot, horizontal_axes, nice_ticks, top_view

    np.testing.assert_allclose(nice_ticks(0, 20), [0, 5, 10, 15, 20])
    np.testing.assert_allclose(nice_ticks(-0.83, 0.91), [-0.5, 0, 0.5])
    np.testing.assert_allclose(nice_ticks(0, 100, 5), [0, 20, 40, 60, 80, 100])
    t = np.linspace(0, 2 * np.pi, 50)
    walk = np.stack([np.cos(t), np.sin(t), 1.5 + 0.02 * np.sin(5 * t)], 1)  # z up (synthetic scenes)
    assert horizontal_axes(walk) == (0, 1)
    assert horizontal_axes(walk[:, [0, 2, 1]]) == (0, 2)  # y up or down (7-Scenes' KinectFusion frame)
    img = cumulative_plot({"a": np.array([0.5, 1.0, np.inf])}, 10, "x", "t")
    assert img.dtype == np.uint8 and img.ndim == 3 and (img < 255).any()
    est = walk[:, :2].copy()
    est[::3] = np.nan  # failures are skipped, not drawn at the origin
    assert top_view(walk[:, :2], {"a": est}, "t").shape[2] == 3


# --- helpers of the independent recomputation ---------------------------------------------------------

def read_pose_lines(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        name, *vals = line.split()
        v = np.array(vals, float)
        T = np.eye(4)
        T[:3, :3] = matrix_from_quat_wxyz(v[:4])
        T[:3, 3] = v[4:]
        out[name] = T
    return out


def recompute(scene_root: Path, test_names: list[str], est: dict[str, np.ndarray]) -> dict:
    """Accuracies and medians in a few lines, without sceneloc.benchmark.metrics."""
    t_err, r_err = [], []
    for name in test_names:
        world_from_cam = np.loadtxt(scene_root / name.replace(".color.png", ".pose.txt"))
        if name not in est:
            t_err.append(np.inf)
            r_err.append(np.inf)
            continue
        E = est[name]
        c_est = -E[:3, :3].T @ E[:3, 3]
        t_err.append(np.linalg.norm(c_est - world_from_cam[:3, 3]))
        R = E[:3, :3] @ world_from_cam[:3, :3]  # est (world->cam) times gt (cam->world)
        r_err.append(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    t_err, r_err = np.array(t_err), np.array(r_err)
    out = {"frames": len(test_names), "localized": len(est)}
    for t, r, key in ((0.02, 2, "acc_2cm_2deg"), (0.05, 5, "acc_5cm_5deg"), (0.10, 10, "acc_10cm_10deg")):
        out[key] = float(np.mean((t_err <= t) & (r_err <= r)))
    med_t, med_r = np.median(t_err), np.median(r_err)
    out["median_t_m"] = None if np.isinf(med_t) else med_t
    out["median_r_deg"] = None if np.isinf(med_r) else med_r
    return out


def test_pose_line_round_trip(tmp_path):
    from sceneloc.benchmark.report import format_pose_line

    T = invert_rigid(look_at(np.array([1.0, 2.0, 1.5]), np.array([0.0, 0.0, 1.0]), roll=0.2))
    line = format_pose_line("seq-03/frame-000012.color.png", T)
    assert line.split()[0] == "seq-03/frame-000012.color.png" and len(line.split()) == 8
    name, *v = line.split()
    q = np.array(v[:4], float)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-6
    (tmp_path / "p.txt").write_text(line + "\n")
    np.testing.assert_allclose(read_pose_lines(tmp_path / "p.txt")[name], T, atol=1e-7)


# --- the SIFT baseline ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sift_scene(tmp_path_factory) -> Path:
    from sceneloc.scenes.synthetic import synth_scene

    # 20 frames a sequence: with 16 (32 training views) SfM split or bent the map in 7 of 11 runs here (18-27
    # of 32 cameras sim3 inliers, median centre error 1.7-9.9 cm); with 20, GLOMAP did in none of 10 runs
    # (40 of 40 inliers, median 0.3-0.6 cm).
    return synth_scene(tmp_path_factory.mktemp("sift") / "room", frames=20, train_seqs=2, test_seqs=1,
                       width=320, height=240, seed=1, progress=False)


def test_nearest_two_matches_opencv_brute_force():
    """The baseline's BLAS matcher finds the same two neighbours and distances as OpenCV's BFMatcher."""
    from sceneloc.benchmark.sift import nearest_two

    rng = np.random.default_rng(0)
    train = rng.integers(0, 256, (700, 128)).astype(np.uint8)  # SIFT-like uint8 rows
    query = np.vstack([train[rng.choice(700, 50)] + rng.integers(0, 3, (50, 128)), rng.integers(0, 256, (250, 128))])
    idx, dist = nearest_two(query.astype(np.float32), train)
    ref = cv2.BFMatcher(cv2.NORM_L2).knnMatch(query.astype(np.float32), train.astype(np.float32), k=2)
    assert idx.shape == dist.shape == (300, 2)
    np.testing.assert_array_equal(idx, [[m[0].trainIdx, m[1].trainIdx] for m in ref])
    np.testing.assert_allclose(dist, [[m[0].distance, m[1].distance] for m in ref], rtol=1e-4, atol=1e-2)
    assert (dist[:50, 0] < 0.5 * dist[:50, 1]).all()  # the perturbed copies pass a ratio test, as they should


@pytest.mark.slow
def test_sift_baseline_localizes_synthetic_frames(sift_scene, tmp_path):
    from sceneloc.benchmark.sift import SiftBaseline, map_bytes
    from sceneloc.scenes.sevenscenes import load_scene

    scene = load_scene(sift_scene)
    baseline, build_s = SiftBaseline.build(scene, tmp_path / "map", progress=False)
    assert build_s > 0 and map_bytes(tmp_path / "map") > 0
    n_points = sum(len(x) for x in baseline.xyz)  # 128 B descriptor + 12 B xyz + 4 B id each, plus retrieval
    retrieval = 4 * (len(baseline.names) * len(baseline.vocab) + baseline.vocab.size + len(baseline.vocab))
    assert baseline.query_bytes() == 144 * n_points + retrieval < map_bytes(tmp_path / "map")
    est = []
    for f in scene.test:
        r = baseline.localize(scene.load_color(f), scene.K)
        assert r.status in ("ok", "failed") and len(r.retrieved) == min(5, len(scene.train))
        est.append(r.cam_from_world)
    t_m, r_deg = frame_errors(est, [f.cam_from_world for f in scene.test])
    # exact synthetic geometry: triangulated points and PnP should be within a few centimetres
    assert np.sum(np.isfinite(t_m)) >= 0.8 * len(t_m)
    assert np.median(t_m) < 0.03 and np.median(r_deg) < 1.0, (np.median(t_m), np.median(r_deg))


# --- end to end -------------------------------------------------------------------------------------

def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sceneloc", *args], capture_output=True, text=True)


@pytest.mark.slow
def test_benchmark_end_to_end(tmp_path):
    out = tmp_path / "run"
    methods = "sceneloc,sift"
    r = _cli("benchmark", "--synthetic", "--out", str(out), "--frames", "16", "--width", "160", "--height", "120",
             "--minutes", "0.2", "--iterations", "40", "--methods", methods, "--quiet", "--parallel")
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    # --parallel (the default from 4 cores): the sift map was built beside the training wherever there are 2 cores
    assert report["environment"]["parallel_build"] == (methods == "sceneloc,sift" and cpu_threads() >= 2)
    if methods == "sceneloc,sift":  # the baseline's map options, as the report and the map itself record them
        options = json.loads((out / "work" / "synthetic" / "sift_map" / "map.json").read_text())["options"]
        assert report["config"]["sift_map"]["synthetic"]["first_octave"] == options["first_octave"] == -1  # 160x120
        assert options["matcher"] == "exhaustive" and options["pose_neighbours"] is None  # 32 images: all pairs
    scene_root = out / "synthetic"
    test_names = [f"seq-03/frame-{i:06d}.color.png" for i in range(16)]
    # the model has keyframes, so its network alone is scored too, as a row of its own
    rows = methods.split(",") + ["sceneloc_network"]
    assert set(report["scenes"]) == {"synthetic"} and set(report["average"]) == set(rows)
    for key in ("torch", "pycolmap", "opencv", "kornia", "numpy", "device", "torch_threads", "cpu_count"):
        assert key in report["environment"]
    for method in rows:
        entry = report["scenes"]["synthetic"][method]
        assert set(entry) == set(METRIC_KEYS)
        for _, _, key in BUCKETS:
            assert 0.0 <= entry[key] <= 1.0
        assert entry["build_s"] > 0 and entry["map_bytes"] > 0 and entry["query_ms_p90"] >= entry["query_ms_median"] > 0
        est = read_pose_lines(out / f"poses_synthetic_{method}.txt")
        assert set(est) <= set(test_names)
        if method == "sift":  # exact synthetic geometry: the comparison below must not be all failures
            assert len(est) >= 8
        mine = recompute(scene_root, test_names, est)
        for key, value in mine.items():
            if value is None:
                assert entry[key] is None, key
            else:
                assert entry[key] == pytest.approx(value, abs=1e-6), key
        assert report["average"][method] == entry  # one scene: the average is that scene
        csv = (out / f"frames_synthetic_{method}.csv").read_text().splitlines()
        assert len(csv) == 1 + len(test_names)
    for png in report["plots"]:
        img = cv2.imread(str(out / png))
        assert img is not None and img.shape[0] > 300 and img.shape[1] > 300
    md = (out / "report.md").read_text()
    assert "| synthetic | sceneloc |" in md and "| synthetic | sceneloc_network |" in md and "average" in md

    # --models reuses the trained model: no training, same model file bytes in the report
    r2 = _cli("benchmark", str(scene_root), "--out", str(tmp_path / "again"), "--models", str(out / "models"),
              "--methods", "sceneloc", "--quiet")
    assert r2.returncode == 0, r2.stderr[-3000:]
    again = json.loads((tmp_path / "again" / "report.json").read_text())
    assert again["scenes"]["synthetic"]["sceneloc"]["map_bytes"] == report["scenes"]["synthetic"]["sceneloc"]["map_bytes"]
    assert not (tmp_path / "again" / "models").exists()
    assert any("reused" in n for n in again["notes"])


@pytest.mark.parametrize("args, needle", [
    (["{missing}"], "no such folder"),
    (["{scene}", "--scenes", "nope"], "no scene named nope"),
    (["{scene}", "--methods", "orb"], "unknown method orb"),
])
def test_bad_input_is_one_line_exit_2(tmp_path, tiny_scene, args, needle):
    args = [a.format(missing=tmp_path / "missing", scene=tiny_scene) for a in args]
    r = _cli("benchmark", *args, "--out", str(tmp_path / "o"), "--quiet")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr
    assert not (tmp_path / "o" / "report.json").exists()


@pytest.mark.slow
def test_benchmark_with_sfm_poses(sift_scene, tmp_path):
    """--poses sfm: the baseline is built from an SfM map (no ground-truth poses), sim3-aligned for scoring."""
    from sceneloc.benchmark.run import run_benchmark

    report = run_benchmark(sift_scene, tmp_path / "run", methods=("sift",), poses="sfm", sfm_mapper="global",
                           progress=False)
    entry = report["scenes"]["room"]["sift"]
    assert report["config"]["poses"] == "sfm" and any("sim3" in n for n in report["notes"])
    map_json = tmp_path / "run" / "work" / "room" / "sfm_map" / "map.json"
    doc = json.loads(map_json.read_text())
    alignment = doc["alignment"]
    # SfM of few views can still vary from run to run (GLOMAP with threads, see sift_scene), so query errors are
    # bounded by the map's error after the sim3 — measured here from the map's aligned camera poses against the
    # scene's ground truth, not taken from what the alignment reports about itself. A missing or wrong alignment
    # (scale ~0.2, another frame) puts the cameras metres off.
    from sceneloc.geometry import camera_center
    from sceneloc.scenes.detect import load_scene

    gt = {f.name: camera_center(f.cam_from_world) for f in load_scene(sift_scene).train}
    centre_err = [np.linalg.norm(camera_center(np.array(im["cam_from_world"])) - gt[im["name"].split(".")[0]])
                  for im in doc["images"] if im["registered"] and im["name"].split(".")[0] in gt]
    assert len(centre_err) >= 10
    map_err_m = float(np.median(centre_err))
    # in the scene's frame and units (the room is 4 m across): a right map was 2.8 mm off in the median, the same
    # map scaled by 0.9 after its alignment 7.6 cm (2026-12-21), which the 0.25 m this bound was before let through
    assert map_err_m < 0.03, map_err_m
    assert alignment["center_error_m"]["median"] == pytest.approx(map_err_m, rel=0.05, abs=1e-4)
    assert entry["frames"] == 20 and entry["localized"] >= 14, entry
    assert entry["median_t_m"] < 2 * map_err_m + 0.05, (entry, map_err_m)
    if alignment["inliers"] >= 0.9 * alignment["matched_images"]:  # a good map: most queries within 10 cm
        assert entry["acc_10cm_10deg"] >= 0.5, entry
    assert not (tmp_path / "run" / "work" / "room" / "sift_map").exists(), "the sfm map is the baseline's map"


@pytest.mark.slow
def test_a_depthless_scene_shares_the_triangulation(tiny_scene, tmp_path):
    """Without depth maps, sceneloc trains on the SIFT baseline's points triangulated from the known poses: one
    triangulation, counted in both methods' build times."""
    import re
    import shutil

    from sceneloc.benchmark.run import run_benchmark
    from sceneloc.network.model_file import read_model_payload

    shutil.copytree(tiny_scene, tmp_path / "room", ignore=shutil.ignore_patterns("*.depth.png"))
    report = run_benchmark(tmp_path / "room", tmp_path / "run", minutes=None, iterations=20, device="cpu",
                           progress=False, parallel=False)
    note = next(n for n in report["notes"] if "no depth maps" in n)
    shared_s = float(re.search(r"once \(([\d.]+) s", note).group(1))
    room = report["scenes"]["room"]
    assert room["sceneloc"]["build_s"] >= shared_s and room["sift"]["build_s"] >= shared_s > 0
    meta = read_model_payload(tmp_path / "run" / "models" / "room.pt")["meta"]
    assert meta["supervision"] == "sfm" and Path(meta["scene"]) == (tmp_path / "run" / "work" / "room" / "sift_map").resolve()
