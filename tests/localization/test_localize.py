"""sceneloc localize / export: poses from a trained model, output files, bad input (through the CLI)."""
import json
import pickle
import struct
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

import sceneloc
from sceneloc.cli.main import main as cli_main
from sceneloc.geometry import backproject_depth, make_rigid, matrix_from_quat_wxyz, pose_error
from sceneloc.localization.localizer import Localizer
from sceneloc.localization.queries import exif_focal_px, gather_queries, read_image
from sceneloc.network.model import OUTPUT_STRIDE, SceneCoordNet, to_network_input
from sceneloc.network.model_file import save_model
from sceneloc.scenes.sevenscenes import load_scene


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "sceneloc", *map(str, args)], capture_output=True, text=True)


THRESHOLD = "20"  # px at 640 width: 5 px in these 160x120 images, a model this small is coarse


# --- accuracy and output consistency ---------------------------------------------------------------

@pytest.mark.slow
def test_training_frames_localize_within_13cm(tiny_scene, small_model):
    scene = load_scene(tiny_scene)
    loc = sceneloc.Localizer(small_model, device="cpu", threshold_px=float(THRESHOLD))
    frames = scene.train[::7]
    errors = []
    for f in frames:
        r = loc.localize(f.color_path)
        assert r.ok, f"{f.name}: {r.reason}"
        assert r.intrinsics_source == "scene" and np.allclose(r.K, scene.K)
        errors.append(pose_error(r.cam_from_world, f.cam_from_world))
        assert r.inliers >= 20 and 0 < r.inlier_ratio <= 1 and r.reprojection_error_px < r.threshold_px
    dt = np.array([e[0] for e in errors])
    # a coarse model: on these 9 frames 9.8 cm median, 16.9 cm at most (AMD EPYC, one thread; 8.2 / 23.8 cm over
    # all 60 training frames)
    assert np.median(dt) < 0.13 and dt.max() < 0.22, dt


@pytest.mark.slow
def test_output_files_read_back_equal_the_results(tiny_scene, small_model, tmp_path):
    scene = load_scene(tiny_scene)
    train_frames = [str(f.color_path) for f in scene.train[:3]]
    args = ["localize", str(small_model), *train_frames, str(tiny_scene), "--threshold", THRESHOLD, "--device", "cpu"]
    assert cli_main([*args, "--out", str(tmp_path / "poses.json")]) == 0
    assert cli_main([*args, "--out", str(tmp_path / "poses.txt")]) == 0
    doc = json.loads((tmp_path / "poses.json").read_text())
    names = train_frames + [str(tiny_scene / f.color_path.relative_to(tiny_scene)) for f in scene.test]
    assert [r["image"] for r in doc["results"]] == names  # in the order given; scene folder = test split
    assert doc["images"] == len(names) and doc["localized"] == sum(r["status"] == "ok" for r in doc["results"])
    assert doc["precision"] == "fp32"  # this model has no int8 calibration

    loc = Localizer(small_model, device="cpu", threshold_px=float(THRESHOLD))  # same process: same numbers
    queries = {q.name: q for q in gather_queries([*train_frames, str(tiny_scene)])}
    lines = {ln.split()[0]: ln.split()[1:] for ln in (tmp_path / "poses.txt").read_text().splitlines()}
    gt = {str(f.color_path): f.cam_from_world for f in scene.train + scene.test}
    n_ok = 0
    for rec in doc["results"]:
        mem = loc.localize(queries[rec["image"]].path, name=rec["image"], query=queries[rec["image"]])
        assert rec["status"] == mem.status and rec["inliers"] == mem.inliers
        if mem.status != "ok":
            assert rec["cam_from_world"] is None and rec["reason"] and rec["image"] not in lines
            continue
        n_ok += 1
        q, t = np.array(rec["cam_from_world"]["quat_wxyz"]), np.array(rec["cam_from_world"]["t"])
        from_json = make_rigid(matrix_from_quat_wxyz(q), t)
        from_txt = make_rigid(matrix_from_quat_wxyz(np.array(lines[rec["image"]][:4], float)),
                              np.array(lines[rec["image"]][4:], float))
        assert np.array_equal(np.array(lines[rec["image"]], float), np.concatenate([q, t]))  # txt == json, exactly
        assert np.array_equal(np.array(rec["world_from_cam"]), mem.world_from_cam)
        assert np.array_equal(t, mem.cam_from_world[:3, 3])
        np.testing.assert_allclose(from_json, mem.cam_from_world, atol=1e-12)
        np.testing.assert_allclose(np.array(rec["camera_center"]), mem.camera_center, atol=0)
        # errors against the ground truth: the same from the file as from memory
        path = str(queries[rec["image"]].path)
        e_file, e_mem = pose_error(from_txt, gt[path]), pose_error(mem.cam_from_world, gt[path])
        np.testing.assert_allclose(e_file, e_mem, atol=1e-9)
        assert rec["reprojection_error_px"] == pytest.approx(mem.reprojection_error_px)
    assert n_ok >= 3 and len(lines) == n_ok  # failed images have no txt line


@pytest.mark.slow
def test_terminal_table_and_array_input(tiny_scene, small_model, capsys):
    scene = load_scene(tiny_scene)
    f = scene.train[5]
    assert cli_main(["localize", str(small_model), str(f.color_path), "--threshold", THRESHOLD, "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert "status" in out and str(f.color_path) in out and "localized 1/1" in out
    loc = Localizer(small_model, device="cpu", threshold_px=float(THRESHOLD))
    by_path = loc.localize(f.color_path)
    by_array = loc.localize(scene.load_color(f), K=scene.K)
    assert by_array.ok and by_array.image == "<array>" and by_array.intrinsics_source == "given"
    np.testing.assert_allclose(by_array.cam_from_world, by_path.cam_from_world, atol=1e-9)


@pytest.mark.slow
def test_other_image_sizes_use_scaled_intrinsics(tiny_scene, small_model):
    scene = load_scene(tiny_scene)
    f = scene.train[10]
    rgb = cv2.resize(scene.load_color(f), (320, 240), interpolation=cv2.INTER_LINEAR)
    loc = Localizer(small_model, device="cpu", threshold_px=float(THRESHOLD))
    r = loc.localize(rgb)  # no K: the model's training camera, scaled to the same aspect ratio
    assert r.intrinsics_source == "model" and np.allclose(r.K, np.diag([2, 2, 1]) @ scene.K)
    assert r.ok, r.reason
    # the network sees the image resized back to the model's 160x120, so with the right intrinsics the pose is the
    # one of that resampled image at its own size with the scene's K. (Against the truth, a model this coarse is
    # sensitive to the resampling's blur: 0.36 m for this frame on an AMD EPYC, 0.06-0.19 m at its own size.)
    resampled = cv2.resize(rgb, (160, 120), interpolation=cv2.INTER_AREA)
    native = loc.localize(resampled, K=scene.K)
    assert native.ok, native.reason
    dt, dr = pose_error(r.cam_from_world, native.cam_from_world)
    assert dt < 1e-3 and dr < 0.05, (dt, dr)
    assert pose_error(r.cam_from_world, f.cam_from_world)[0] < 0.5


def test_trainer_model_through_the_cli(kf_scene, trained_kf_model, tmp_path):
    """The real trainer's model file (conftest's trained_kf_model) works end to end: its test frames come back ok
    within 2 cm of the ground truth, or failed with a reason."""
    r = run_cli("localize", trained_kf_model, kf_scene / "seq-03", "--out", tmp_path / "o.json", "--device", "cpu")
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "o.json").read_text())
    scene = load_scene(kf_scene)
    assert [x["image"] for x in doc["results"]] == [str(f.color_path) for f in scene.test]
    for rec, f in zip(doc["results"], scene.test):
        assert (rec["cam_from_world"] is None) == (rec["status"] == "failed") == bool(rec["reason"])
        if rec["status"] == "ok":
            c = rec["cam_from_world"]
            dt, dr = pose_error(make_rigid(matrix_from_quat_wxyz(np.array(c["quat_wxyz"])), np.array(c["t"])),
                                f.cam_from_world)
            assert dt < 0.02 and np.degrees(dr) < 1.0, (rec["image"], dt, np.degrees(dr))
    assert sum(x["status"] == "ok" for x in doc["results"]) >= 0.9 * len(scene.test)


def test_untrained_model_gives_failures_not_poses(tiny_scene, tmp_path):
    """An untrained network predicts about one point everywhere: RANSAC may find "inliers", but no pose is given."""
    scene = load_scene(tiny_scene)
    arch = {"encoder_width": 8, "channels": 64, "head_hidden": 64}
    torch.manual_seed(0)
    model = tmp_path / "untrained.pt"
    save_model(model, SceneCoordNet(center=(0.0, 0.0, 1.0), scale=2.0, **arch).eval(),
               {"arch": arch, "train_size": [scene.width, scene.height], "K": scene.K.tolist()})
    loc = Localizer(model, device="cpu", threshold_px=40.0)
    for f in scene.train[::10]:
        r = loc.localize(f.color_path)
        assert r.status == "failed" and r.cam_from_world is None and r.reason and not r.bad_input
        assert r.to_dict()["cam_from_world"] is None and r.to_dict()["world_from_cam"] is None


# --- inputs ----------------------------------------------------------------------------------------

@pytest.mark.slow
def test_int8_queries_stay_close_to_fp32(tiny_scene, small_model, tmp_path):
    """The int8 encoder (calibrated on training views) moves the predicted points far less than the model's
    own error against the depth maps, and localizes the same frames as fp32."""
    from sceneloc.files import write_payload
    from sceneloc.network import int8
    from sceneloc.network.model_file import load_model, read_model_payload
    from sceneloc.network.predict import predict_coords

    if not int8.available():
        pytest.skip(f"this torch has no {int8.ENGINE} int8 kernels")
    scene = load_scene(tiny_scene)
    payload = read_model_payload(small_model)
    views = [to_network_input(scene.load_color(f)) for f in scene.train[::6]]
    payload["meta"]["int8"] = int8.calibrate(load_model(small_model).inference_net.encoder, views)
    path = tmp_path / "int8.pt"
    write_payload(path, payload)
    model = load_model(path)
    s = OUTPUT_STRIDE
    moved, model_error = [], []
    for f in scene.test[::5]:
        rgb = scene.load_color(f)
        xyz, _ = predict_coords(model, rgb, scene.K)
        xyz8, _ = predict_coords(model, rgb, scene.K, int8=True)
        gt = backproject_depth(scene.load_depth(f), scene.K, f.world_from_cam)[s // 2::s, s // 2::s].reshape(-1, 3)
        ok = np.isfinite(gt).all(1)
        moved.append(np.linalg.norm(xyz8 - xyz, axis=1)[ok])
        model_error.append(np.linalg.norm(xyz - gt, axis=1)[ok])
    moved, model_error = np.median(np.concatenate(moved)), np.median(np.concatenate(model_error))
    assert moved < 0.25 * model_error, (moved, model_error)
    fp32 = Localizer(path, device="cpu", threshold_px=float(THRESHOLD), precision="fp32")
    auto = Localizer(path, device="cpu", threshold_px=float(THRESHOLD))
    assert fp32.precision == "fp32" and auto.precision == "int8"
    for f in scene.train[::7]:
        a, b = fp32.localize(f.color_path), auto.localize(f.color_path)
        assert a.ok and b.ok, (a.reason, b.reason)
        assert pose_error(b.cam_from_world, f.cam_from_world)[0] < 0.4


@pytest.mark.slow
def test_int8_needs_a_calibrated_model(tiny_scene, small_model):
    """A model without an int8 record (this one is not made by sceneloc.train) runs fp32 under auto."""
    assert Localizer(small_model, device="cpu").precision == "fp32"
    frame = load_scene(tiny_scene).test[0].color_path
    line = _one_error_line(run_cli("localize", small_model, frame, "--precision", "int8"))
    assert str(small_model) in line and "no int8 calibration" in line


def test_sequence_folder_gives_colour_frames_only(tiny_scene):
    queries = gather_queries([str(tiny_scene / "seq-01")])
    assert len(queries) == 30 and all(q.name.endswith(".color.png") for q in queries)
    assert queries[0].name == str(tiny_scene / "seq-01" / "frame-000000.color.png")
    assert queries[0].scene_K is not None  # frames of a scene folder carry its intrinsics


def _tiff_with_f35(f35: int, endian: str) -> bytes:
    e = "<" if endian == "II" else ">"
    ifd0 = struct.pack(e + "H", 1) + struct.pack(e + "HHII", 0x8769, 4, 1, 26) + struct.pack(e + "I", 0)
    exif = struct.pack(e + "H", 1) + struct.pack(e + "HHIHH", 0xA405, 3, 1, f35, 0) + struct.pack(e + "I", 0)
    return endian.encode() + struct.pack(e + "HI", 42, 8) + ifd0 + exif


def test_exif_focal_length(tmp_path):
    for endian in ("II", "MM"):
        assert exif_focal_px(_tiff_with_f35(35, endian), 1024, 768) == pytest.approx(35 * 1280 / np.hypot(36, 24))
    assert exif_focal_px(_tiff_with_f35(0, "II"), 640, 480) is None  # 0 = unknown
    assert exif_focal_px(b"garbage", 640, 480) is None and exif_focal_px(b"II*\x00\xff\xff\xff\x7f", 10, 10) is None
    # a JPEG with an EXIF block: OpenCV hands the block over and read_image finds the focal length
    ok, jpg = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))
    app1 = b"Exif\x00\x00" + _tiff_with_f35(50, "MM")
    data = jpg.tobytes()
    (tmp_path / "a.jpg").write_bytes(data[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + data[2:])
    rgb, focal = read_image(tmp_path / "a.jpg")
    assert rgb.shape == (48, 64, 3) and focal == pytest.approx(50 * 80 / np.hypot(36, 24))


def test_real_photo_exif_and_real_7scenes_layout(stairs_sample):
    lund = stairs_sample.parent / "lund" / "01.jpg"
    if lund.exists():  # 1024x768 street photo, FocalLengthIn35mmFilm = 35
        rgb, focal = read_image(lund)
        assert rgb.shape == (768, 1024, 3) and focal == pytest.approx(35 * 1280 / np.hypot(36, 24))
    queries = gather_queries([str(stairs_sample)])  # scene folder: its test split (seq-01, seq-04), .color.jpg
    assert [q.name.split("/")[-2] for q in queries] == ["seq-01"] * 3 + ["seq-04"] * 3
    assert all(q.name.endswith(".color.jpg") for q in queries)
    assert np.allclose(queries[0].scene_K, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])


# --- bad input through the CLI ---------------------------------------------------------------------

def _one_error_line(r) -> str:
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.startswith("sceneloc: error:")]
    assert len(lines) == 1, r.stderr
    return lines[0]


@pytest.mark.slow
def test_unreadable_image(small_model, tmp_path):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG not really")
    line = _one_error_line(run_cli("localize", small_model, bad, "--out", tmp_path / "o.json"))
    assert str(bad) in line and "cannot read image" in line
    line = _one_error_line(run_cli("localize", small_model, tmp_path / "missing.jpg"))
    assert "missing.jpg" in line and "no such image" in line


@pytest.mark.slow
def test_one_bad_image_in_a_batch(tiny_scene, small_model, tmp_path):
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"")
    scene = load_scene(tiny_scene)
    good = [scene.train[0].color_path, scene.train[14].color_path]
    r = run_cli("localize", small_model, good[0], bad, good[1], "--out", tmp_path / "o.json", "--threshold", THRESHOLD,
                "--device", "cpu", "--threads", "1")
    assert r.returncode == 0, r.stderr
    assert f"warning: {bad}: cannot read image" in r.stderr
    res = json.loads((tmp_path / "o.json").read_text())["results"]
    assert [x["image"] for x in res] == [str(good[0]), str(bad), str(good[1])]
    assert res[1]["status"] == "failed" and "cannot read image" in res[1]["reason"]
    assert res[0]["status"] == res[2]["status"] == "ok"


@pytest.mark.slow
def test_folder_without_images(small_model, tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no images here")
    line = _one_error_line(run_cli("localize", small_model, tmp_path / "empty"))
    assert str(tmp_path / "empty") in line and "no images" in line


def test_model_that_is_not_a_sceneloc_model(tiny_scene, tmp_path):
    img = next((tiny_scene / "seq-01").glob("*.color.png"))
    text = tmp_path / "model.txt"
    text.write_text("hello")
    assert str(text) in _one_error_line(run_cli("localize", text, img))
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {"w": torch.zeros(3)}}, other)
    assert "not a sceneloc model" in _one_error_line(run_cli("localize", other, img))
    assert "not a sceneloc model" in _one_error_line(run_cli("export", other, tmp_path / "x.ply"))


class _CreatesMarker:
    """Unpickling this would create a file (the stand-in for running arbitrary code)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("writer", ["pickle", "torch"])
def test_pickle_that_would_run_code_is_refused(tiny_scene, tmp_path, writer):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    payload = {"format": "sceneloc-model", "version": 1, "meta": _CreatesMarker(marker)}
    if writer == "pickle":
        evil.write_bytes(pickle.dumps(payload))
    else:
        torch.save(payload, evil)
    assert not marker.exists()
    img = next((tiny_scene / "seq-01").glob("*.color.png"))
    line = _one_error_line(run_cli("localize", evil, img))
    assert str(evil) in line and "not a sceneloc model" in line
    assert not marker.exists()


@pytest.mark.slow
def test_intrinsics_that_do_not_fit_the_image(tiny_scene, small_model, tmp_path):
    img = next((tiny_scene / "seq-01").glob("*.color.png"))  # 160x120
    line = _one_error_line(run_cli("localize", small_model, img, "--intrinsics", "525,525,320,240"))
    assert str(img) in line and "principal point" in line and "160x120" in line
    line = _one_error_line(run_cli("localize", small_model, img, "--intrinsics", "525,525,80"))
    assert "fx,fy,cx,cy" in line
    assert "--focal" in _one_error_line(run_cli("localize", small_model, img, "--focal", "-3"))
    # another aspect ratio, no EXIF, no scene: say which option to pass
    square = tmp_path / "square.png"
    cv2.imwrite(str(square), np.full((100, 100, 3), 128, np.uint8))
    line = _one_error_line(run_cli("localize", small_model, square))
    assert str(square) in line and "--focal" in line and "--intrinsics" in line


# --- export ----------------------------------------------------------------------------------------

@pytest.mark.slow
def test_export_point_cloud(tiny_scene, small_model, tmp_path):
    import trimesh

    out = tmp_path / "cloud.ply"
    r = run_cli("export", small_model, out, "--max-frames", "4", "--device", "cpu")  # scene from the model's metadata
    assert r.returncode == 0, r.stderr
    cloud = trimesh.load(out)
    assert len(cloud.vertices) == 4 * 20 * 15 and cloud.colors.shape == (4 * 20 * 15, 4)
    assert not list(tmp_path.glob(".*tmp"))
    # the points are the model's scene coordinates: close to the true ones of the same frames and cells
    scene = load_scene(tiny_scene)
    s = OUTPUT_STRIDE
    picked = [scene.train[i] for i in np.linspace(0, len(scene.train) - 1, 4).round().astype(int)]
    gt = np.concatenate([backproject_depth(scene.load_depth(f), scene.K, f.world_from_cam)[s // 2::s, s // 2::s]
                         .reshape(-1, 3) for f in picked])
    assert np.nanmedian(np.linalg.norm(cloud.vertices - gt, axis=1)) < 0.3
    rgb0 = scene.load_color(picked[0])
    assert np.array_equal(cloud.colors[:3, :3], rgb0[s // 2, [s // 2, s // 2 + s, s // 2 + 2 * s]])
    assert len(np.unique(cloud.colors[:, :3], axis=0)) > 50


@pytest.mark.slow
def test_export_needs_a_scene(small_model, tmp_path):
    payload = torch.load(small_model, weights_only=True)
    payload["meta"].pop("scene")
    anon = tmp_path / "anon.pt"
    torch.save(payload, anon)
    line = _one_error_line(run_cli("export", anon, tmp_path / "c.ply"))
    assert "--scene" in line
    assert not (tmp_path / "c.ply").exists()


def test_queries_run_numpy_and_opencv_blas_on_one_thread():
    """Both bundled OpenBLAS copies are on one thread inside a query's context and as they were after it."""
    import cv2  # noqa: F401
    from threadpoolctl import threadpool_info

    from sceneloc.runtime import one_blas_thread

    def openblas():
        return {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["internal_api"] == "openblas"}

    before = openblas()
    assert any("numpy" in p for p in before), before
    with one_blas_thread():
        assert set(openblas().values()) == {1}
    assert openblas() == before
