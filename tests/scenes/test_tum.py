"""The TUM RGB-D reader: association and interpolation against a known motion, depth scale, the split rule, the
lens, bad input through the CLI, the real freiburg1_rpy sequence and the TUM trajectory output."""
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from sceneloc.cli.main import main as cli_main
from sceneloc.errors import InputError
from sceneloc.geometry import (
    intrinsics_matrix,
    invert_rigid,
    look_at,
    make_rigid,
    matrix_from_quat_wxyz,
    quat_wxyz_from_matrix,
    quat_xyzw_from_wxyz,
    undistorted_pinhole,
)
from sceneloc.localization.lens import MapCamera
from sceneloc.localization.localizer import LocalizationResult
from sceneloc.localization.output import query_timestamps, to_json, tum_lines
from sceneloc.localization.queries import Query
from sceneloc.scenes import tum
from sceneloc.scenes.detect import load_scene, scene_layout
from sceneloc.scenes.synthetic import make_room, render

TUM_RPY = Path(__file__).resolve().parents[2] / "../shared/data/tum_fr1_rpy"
W, H = 80, 60
K_SYN = intrinsics_matrix(60.0, 60.0, 40.0, 30.0)
T0, FRAME_DT, N_FRAMES = 1000.0, 0.1, 16
GAP_FRAME = 13  # the ground truth has a gap around this frame


def motion_world_from_cam(t: float) -> np.ndarray:
    """A camera turning at a constant rate about a fixed axis while moving at constant velocity: slerp and linear
    interpolation between any two of its samples give it back exactly."""
    c0 = np.array([0.2, -0.1, 1.4])
    base = look_at(c0, c0 + np.array([1.0, 0.3, -0.1]))
    R = cv2.Rodrigues(np.array([0.1, 0.9, 0.2]) * 0.6 * (t - T0))[0]
    return make_rigid(base[:3, :3] @ R, c0 + np.array([0.05, 0.02, -0.01]) * (t - T0))


def write_gt_line(t: float, world_from_cam: np.ndarray) -> str:
    q = quat_xyzw_from_wxyz(quat_wxyz_from_matrix(world_from_cam[:3, :3]))
    return f"{t:.6f} " + " ".join(f"{v:.12f}" for v in (*world_from_cam[:3, 3], *q))


@pytest.fixture(scope="module")
def synth_seq(tmp_path_factory) -> Path:
    """16 frames at 10 Hz rendered at 80x60 with depth; ground truth at 100 Hz offset by 3 ms from the frames (so
    every frame is interpolated), with a gap of 60 ms around frame 13; depth stamped 4 ms after each frame."""
    root = tmp_path_factory.mktemp("tum") / "synthseq"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    room = make_room(seed=2)
    rgb_lines, depth_lines = ["# colour images", "# timestamp filename"], ["# depth maps"]
    for i in range(N_FRAMES):
        t = T0 + FRAME_DT * i
        img, depth = render(room, K_SYN, invert_rigid(motion_world_from_cam(t)), W, H)
        cv2.imwrite(str(root / f"rgb/{t:.6f}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / f"depth/{t + 0.004:.6f}.png"), np.round(depth * tum.DEPTH_SCALE).astype(np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
    gap = T0 + FRAME_DT * GAP_FRAME
    gt = ["# ground truth", "# timestamp tx ty tz qx qy qz qw"]
    for k in range(-2, int(N_FRAMES * FRAME_DT * 100) + 2):
        t = T0 - 0.003 + 0.01 * k
        if abs(t - gap) < 0.03:
            continue
        gt.append(write_gt_line(t, motion_world_from_cam(t)))
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    np.savetxt(root / "intrinsics.txt", K_SYN)
    return root


def test_detected_and_interpolated_poses_match_the_motion(synth_seq):
    assert scene_layout(synth_seq) == "tum"
    scene = load_scene(synth_seq)
    frames = scene.train + scene.test
    assert len(frames) == N_FRAMES - 1 and scene.without_groundtruth == [f"synthseq/{T0 + FRAME_DT * GAP_FRAME:.6f}"]
    assert scene.summary()["frames_without_groundtruth"] == 1
    for f in frames:
        assert f.name == f"synthseq/{f.timestamp:.6f}"
        np.testing.assert_allclose(f.world_from_cam, motion_world_from_cam(f.timestamp), atol=1e-6)
    np.testing.assert_allclose(scene.K, K_SYN)
    assert scene.lenses() == [] and scene.intrinsics_source == "intrinsics.txt"


def test_depth_scale_round_trips_and_rendered_depth_agrees(synth_seq):
    scene = load_scene(synth_seq)
    room = make_room(seed=2)
    f = scene.train[0]
    _, depth = render(room, K_SYN, f.cam_from_world, W, H)
    got = scene.load_depth(f)
    assert f.depth_path.name == f"{f.timestamp + 0.004:.6f}.png"  # nearest depth stamp, 4 ms later
    raw = cv2.imread(str(f.depth_path), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(got, raw.astype(np.float32) / 5000.0)
    np.testing.assert_allclose(got[depth > 0], depth[depth > 0], atol=0.5 / 5000 + 1e-6)


def test_split_rule_and_split_file(synth_seq, tmp_path):
    assert tum.default_test_blocks(241) == [(65, 94), (146, 175)]  # 30 frames each, centred at 80.3 and 160.7
    assert tum.default_test_blocks(16) == [(4, 5), (10, 11)]
    scene = load_scene(synth_seq)
    index = {f"{T0 + FRAME_DT * i:.6f}": i for i in range(N_FRAMES)}
    assert sorted(index[f.name.split("/")[1]] for f in scene.test) == [4, 5, 10, 11]
    assert scene.summary()["split"]["test_blocks"][0]["first"] == 4
    copy = tmp_path / "synthseq"
    shutil.copytree(synth_seq, copy)
    (copy / "split.txt").write_text("# my split\ntest 0 2\ntest_time 1001.45 1001.65\n")
    s2 = load_scene(copy)
    assert sorted(index[f.name.split("/")[1]] for f in s2.test) == [0, 1, 2, 15]  # 13 has no ground truth
    assert s2.summary()["split"]["rule"].startswith("split.txt")


def test_dataset_root_with_test_sequences(synth_seq, tmp_path):
    root = tmp_path / "office"
    for name in ("seq_a", "seq_b"):
        shutil.copytree(synth_seq, root / name)
    shutil.copy(synth_seq / "intrinsics.txt", root / "intrinsics.txt")
    (root / "test_sequences.txt").write_text("seq_b\n")
    scene = load_scene(root)
    assert {f.name.split("/")[0] for f in scene.train} == {"seq_a"} and {f.name.split("/")[0] for f in scene.test} == {"seq_b"}
    assert scene.summary()["split"]["test_sequences"] == ["seq_b"]


def _distort(pinhole_src: np.ndarray, K_src: np.ndarray, K_cv: np.ndarray, dist, w: int, h: int, interp) -> np.ndarray:
    """What a camera with OpenCV's distortion ``dist`` (K_cv: OpenCV pixel convention) sees, from a pinhole image
    of the same centre with K_src (COLMAP convention)."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], 1)[:, None, :]
    xy = cv2.undistortPoints(pts, K_cv, np.asarray(dist, float), None, None, None,
                                 (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))[:, 0]
    map_x = (K_src[0, 0] * xy[:, 0] + K_src[0, 2] - 0.5).reshape(h, w).astype(np.float32)
    map_y = (K_src[1, 1] * xy[:, 1] + K_src[1, 2] - 0.5).reshape(h, w).astype(np.float32)
    return cv2.remap(pinhole_src, map_x, map_y, interp, borderMode=cv2.BORDER_CONSTANT)


def test_distorted_frames_undistort_back_to_the_pinhole_image(tmp_path):
    """fr1's lens at 160x120: frames distorted by OpenCV's model from a wide pinhole render come back, through the
    reader, as the pinhole camera the reader names renders them (colour and depth)."""
    w, h = 160, 120
    root = tmp_path / "office_fr1_test"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    (fx, fy, cx, cy), dist = tum.CALIBRATIONS["fr1"]
    s = w / 640
    # OpenCV's convention (first pixel centre at 0), as TUM publishes it, at this size: scaling holds in COLMAP's
    K_cv = intrinsics_matrix(fx * s, fy * s, (cx + 0.5) * s - 0.5, (cy + 0.5) * s - 0.5)
    K_src = intrinsics_matrix(fx * s, fy * s, w, h)  # a 2w x 2h pinhole canvas around the same centre
    room = make_room(seed=4)
    world_from_cam = look_at(np.array([0.0, 0.0, 1.4]), np.array([1.0, 0.4, 1.2]))
    img, depth = render(room, K_src, invert_rigid(world_from_cam), 2 * w, 2 * h)
    cv2.imwrite(str(root / "rgb/5.000000.png"), cv2.cvtColor(_distort(img, K_src, K_cv, dist, w, h, cv2.INTER_LINEAR),
                                                             cv2.COLOR_RGB2BGR))
    d = _distort(np.round(depth * 5000).astype(np.uint16), K_src, K_cv, dist, w, h, cv2.INTER_NEAREST)
    cv2.imwrite(str(root / "depth/5.000000.png"), d)
    (root / "rgb.txt").write_text("5.000000 rgb/5.000000.png\n")
    (root / "depth.txt").write_text("5.000000 depth/5.000000.png\n")
    (root / "groundtruth.txt").write_text(write_gt_line(5.0, world_from_cam) + "\n")
    (root / "split.txt").write_text("test 0 0\n")
    scene = load_scene(root)
    assert scene.lens["model"] == "FULL_OPENCV" and scene.intrinsics_source.startswith("TUM fr1")
    np.testing.assert_allclose(scene.lens["params"][2:4], [(cx + 0.5) * s, (cy + 0.5) * s])  # COLMAP's +0.5
    pin = undistorted_pinhole(scene.lens["model"], w, h, scene.lens["params"])
    assert (scene.width, scene.height) == (pin.width, pin.height) and (scene.width, scene.height) != (w, h)
    frame = scene.test[0]
    expected, expected_depth = render(room, scene.K, frame.cam_from_world, scene.width, scene.height)
    got, got_depth = scene.load_color(frame), scene.load_depth(frame)
    inner = np.s_[6:-6, 6:-6]
    gray = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float32) for x in (got, expected)]
    (dx, dy), _ = cv2.phaseCorrelate(*gray)
    assert np.hypot(dx, dy) < 0.1  # a convention error of half a pixel shows here (0.37 px at this size)
    err = np.abs(got.astype(float) - expected)[inner].mean()  # two resamplings of an aliased texture: not 0
    raw = cv2.resize(cv2.imread(str(frame.color_path))[..., ::-1], (scene.width, scene.height))
    assert err < 0.5 * np.abs(raw.astype(float) - expected)[inner].mean()
    both = (got_depth > 0) & (expected_depth > 0)
    assert both[inner].mean() > 0.95
    assert np.median(np.abs(got_depth - expected_depth)[both] / expected_depth[both]) < 0.005
    assert set(np.unique(got_depth)) <= set(np.unique(d.astype(np.float32) / 5000))  # nearest: no blended depths
    # the lens the model file records undistorts a raw frame to the same pixels, as sceneloc localize will
    (record,) = scene.lenses()
    np.testing.assert_array_equal(MapCamera.from_meta(record).undistort(cv2.imread(str(frame.color_path))[..., ::-1]),
                                  got)
    np.testing.assert_allclose(MapCamera.from_meta(record).K, scene.K)


def test_no_intrinsics_is_one_clear_error(synth_seq, tmp_path):
    copy = tmp_path / "synthseq"
    shutil.copytree(synth_seq, copy)
    (copy / "intrinsics.txt").unlink()
    with pytest.raises(InputError, match="names no TUM camera"):
        load_scene(copy)
    assert load_scene(copy, K=K_SYN).intrinsics_source == "given (K)"


BAD_INPUTS = {  # file, how to break it, the line the message must name
    "malformed rgb line": ("rgb.txt", lambda ls: ls[:3] + ["1000.100000"] + ls[4:], 4),
    "timestamp not a number": ("rgb.txt", lambda ls: ls[:3] + ["abc rgb/x.png"] + ls[4:], 4),
    "unsorted rgb": ("rgb.txt", lambda ls: ls[:2] + [ls[3], ls[2]] + ls[4:], 4),
    "duplicate groundtruth": ("groundtruth.txt", lambda ls: ls[:5] + [ls[4]] + ls[5:], 6),
    "malformed groundtruth": ("groundtruth.txt", lambda ls: ls[:3] + [" ".join(ls[3].split()[:5])] + ls[4:], 4),
    "missing image": ("rgb.txt", lambda ls: ls[:4] + ["1000.150000 rgb/nope.png"] + ls[4:], 5),
    "missing depth": ("depth.txt", lambda ls: ls[:2] + ["1000.050000 depth/nope.png"] + ls[2:], 3),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_one_line_naming_file_and_line(case, synth_seq, tmp_path, capsys):
    fname, edit, line = BAD_INPUTS[case]
    copy = tmp_path / "synthseq"
    shutil.copytree(synth_seq, copy)
    lines = (copy / fname).read_text().splitlines()
    (copy / fname).write_text("\n".join(edit(lines)) + "\n")
    assert cli_main(["info", str(copy)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert f"{copy / fname}:{line}:" in err, err


# --- trajectories in the TUM format -----------------------------------------------------------------

def test_tum_output_reads_back_as_the_json_poses(tmp_path):
    rng = np.random.default_rng(0)
    results, queries = [], []
    for i in range(4):
        R = cv2.Rodrigues(rng.normal(size=3))[0]
        cam_from_world = make_rigid(R, rng.normal(size=3))
        ok = i != 2
        results.append(LocalizationResult(f"seq/{1305031910.765238 + i / 30:.6f}.png", "ok" if ok else "failed",
                                          cam_from_world=cam_from_world if ok else None))
        queries.append(Query(results[-1].image, Path(results[-1].image)))
    stamps = query_timestamps(queries)
    path = tmp_path / "poses.tum.txt"
    path.write_text("".join(line + "\n" for line in tum_lines(results, stamps)))
    t, world_from_cam = tum.read_tum_trajectory(path)
    doc = to_json(results, "model.pt", 10.0)
    ok = [r for r in doc["results"] if r["status"] == "ok"]
    assert len(t) == 3 and np.allclose(t, [stamps[i] for i in (0, 1, 3)], atol=1e-6, rtol=0)
    for r, T in zip(ok, world_from_cam):
        json_world_from_cam = np.array(r["world_from_cam"])
        np.testing.assert_allclose(T, json_world_from_cam, atol=1e-9)
        c = r["cam_from_world"]
        np.testing.assert_allclose(invert_rigid(make_rigid(matrix_from_quat_wxyz(np.array(c["quat_wxyz"])), c["t"])),
                                   T, atol=1e-9)
    with pytest.raises(InputError, match="needs a timestamp"):
        query_timestamps([Query("photos/kitchen.png", Path("photos/kitchen.png"))])


# --- the real sequence ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rpy():
    if not TUM_RPY.is_dir():
        pytest.skip("../shared/data/tum_fr1_rpy is absent")
    return load_scene(TUM_RPY)


def test_real_sequence_frames_split_and_depth(rpy):
    s = rpy.summary()
    assert s["split"]["frames"] == 241
    # 3 frames fall in a 130 ms gap of the motion capture (1305031244.83-245.03 s): left out, counted
    assert len(rpy.train) + len(rpy.test) + s["frames_without_groundtruth"] == 241
    assert s["frames_without_groundtruth"] == 3 and len(rpy.train) == 181 and len(rpy.test) == 57
    assert [(b["first"], b["last"]) for b in s["split"]["test_blocks"]] == [(65, 94), (146, 175)]
    assert all(f.depth_path is not None for f in rpy.train + rpy.test) and s["frames_without_depth"] == 0
    assert rpy.lens["model"] == "FULL_OPENCV" and (rpy.width, rpy.height) == (602, 449)


def test_real_sequence_depth_and_poses_agree_with_sift_matches(rpy):
    """SIFT keypoints of one frame lifted with its depth and moved by the ground truth into the frame 0.1 s later
    land on their matches there: a median of a few pixels (rolling shutter and mocap timing are real)."""
    a, b = rpy.train[10], rpy.train[11]
    assert abs(b.timestamp - a.timestamp - 0.1) < 0.01
    ga, gb = (cv2.cvtColor(rpy.load_color(f), cv2.COLOR_RGB2GRAY) for f in (a, b))
    sift = cv2.SIFT_create(2000)
    ka, da = sift.detectAndCompute(ga, None)
    kb, db = sift.detectAndCompute(gb, None)
    matches = [m for m, n in cv2.BFMatcher().knnMatch(da, db, k=2) if m.distance < 0.7 * n.distance]
    depth = rpy.load_depth(a)
    pa = np.array([ka[m.queryIdx].pt for m in matches])  # OpenCV pixel indices
    pb = np.array([kb[m.trainIdx].pt for m in matches])
    z = depth[np.round(pa[:, 1]).astype(int), np.round(pa[:, 0]).astype(int)]
    keep = z > 0
    uv1 = np.c_[pa[keep] + 0.5, np.ones(keep.sum())]  # COLMAP convention for K
    X_a = (np.linalg.inv(rpy.K) @ uv1.T) * z[keep]
    X_b = (b.cam_from_world @ a.world_from_cam @ np.r_[X_a, np.ones((1, X_a.shape[1]))])[:3]
    proj = (rpy.K @ X_b)[:2] / X_b[2] - 0.5
    err = np.linalg.norm(proj.T - pb[keep], axis=1)
    assert keep.sum() > 100 and np.median(err) < 4.0, (keep.sum(), np.median(err))
