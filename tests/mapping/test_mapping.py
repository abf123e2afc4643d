"""``sceneloc map``: SfM on synthetic and real images, known-pose triangulation, bad input through the CLI."""
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from sceneloc.scenes.synthetic import synth_scene  # before pycolmap: its import order matters for the renderer

LUND = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "lund"


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "sceneloc", "map", *map(str, args)], capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parents[2])


def assert_one_error_line(r, *fragments):
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("sceneloc: error")]
    assert len(errors) == 1, r.stderr
    for frag in fragments:
        assert frag in errors[0], errors[0]


@pytest.fixture(scope="module")
def lap_scene(tmp_path_factory) -> Path:
    """One lap around a synthetic room, dense enough for SfM at 320x240 (60 frames)."""
    return synth_scene(tmp_path_factory.mktemp("map") / "lap", frames=60, train_seqs=1, test_seqs=0, width=320,
                       height=240, seed=1, progress=False)


@pytest.fixture(scope="module")
def short_scene(tmp_path_factory) -> Path:
    return synth_scene(tmp_path_factory.mktemp("map") / "short", frames=20, train_seqs=1, test_seqs=1, width=320,
                       height=240, seed=2, progress=False)


def reprojection_errors(m) -> np.ndarray:
    """Per observation: |project(K, cam_from_world, xyz) - keypoint| in px, from map.json alone."""
    from sceneloc.geometry import project

    row = m.point_index()
    errs = []
    for im in m.images:
        if im.registered and len(im.point_ids):
            uv, z = project(im.K, im.cam_from_world, m.xyz[[row[int(p)] for p in im.point_ids]])
            assert np.all(z > 0)
            errs.append(np.linalg.norm(uv - im.keypoints_xy, axis=1))
    return np.concatenate(errs)


@pytest.mark.slow
def test_synthetic_sfm_registers_all_and_aligns(lap_scene, tmp_path):
    import pycolmap

    from sceneloc.geometry import pose_error
    from sceneloc.mapping.build import map_images
    from sceneloc.mapping.map_folder import describe_map, load_map
    from sceneloc.scenes.sevenscenes import load_scene

    out = tmp_path / "map"
    r = map_images(lap_scene, out, align_to=lap_scene, progress=False)
    assert r.registered == r.total == 60
    assert r.alignment["center_error_m"]["median"] < 0.01
    assert r.alignment["rotation_error_deg"]["median"] < 0.2
    assert r.mean_reprojection_error_px < 1.0 and r.num_points > 1000

    # map.json agrees with itself and with the scene.
    m = load_map(out)
    gt = {f"{f.name}.color.png": f.cam_from_world for f in load_scene(lap_scene).train}
    errs = np.array([pose_error(im.cam_from_world, gt[im.name]) for im in m.images])
    assert np.median(errs[:, 0]) < 0.01 and np.degrees(np.median(errs[:, 1])) < 0.2
    assert np.median(reprojection_errors(m)) < 0.5
    for k in range(0, len(m.point_ids), 97):  # tracks point back at observations of the same point
        for img, obs in m.tracks[k]:
            assert m.images[img].point_ids[obs] == m.point_ids[k]
    assert all(len(t) >= 2 for t in m.tracks)
    assert m.meta["pixel_convention"].startswith("COLMAP")
    assert pycolmap.Reconstruction(out / "sfm").num_reg_images() == 60
    assert describe_map(out)["registered"] == 60

    # A second run reuses features and matches.
    r2 = map_images(lap_scene, out, align_to=lap_scene, progress=False)
    assert "extract" not in r2.timings_s and "match" not in r2.timings_s
    assert r2.registered == 60

    # Global mapping (GLOMAP) on the same database.
    r3 = map_images(lap_scene, out, mapper="global", align_to=lap_scene, progress=False)
    assert "match" not in r3.timings_s and r3.registered >= 54
    assert r3.alignment["center_error_m"]["median"] < 0.05
    assert load_map(out).meta["options"]["mapper"] == "global"


@pytest.mark.slow
def test_poses_from_keeps_poses_and_triangulates_precisely(short_scene, tmp_path):
    import pycolmap

    from sceneloc.mapping.build import map_images
    from sceneloc.mapping.map_folder import load_map
    from sceneloc.scenes.sevenscenes import load_scene

    out = tmp_path / "tri"
    r = map_images(short_scene, out, poses_from=short_scene, matcher="vocabtree", progress=False)  # local tree
    assert (out / "vocab_tree.bin").is_file()
    scene = load_scene(short_scene)
    assert r.registered == r.total == len(scene.train)
    assert r.undistorted_dir is None
    m = load_map(out)
    gt = {f"{f.name}.color.png": f.cam_from_world for f in scene.train}
    for im in m.images:
        np.testing.assert_allclose(im.cam_from_world, gt[im.name], atol=1e-9)
        np.testing.assert_allclose(im.K, scene.K, atol=1e-9)
    errs = reprojection_errors(m)
    assert len(errs) > 1000
    assert np.median(errs) < 0.5 and np.percentile(errs, 95) < 1.0
    assert np.all(m.point_errors < 1.0 + 3.0)  # COLMAP's 4 px filter bounds every point

    # The SIFT baseline's contract: sfm/ observations index the database's keypoints of the same image.
    rec = pycolmap.Reconstruction(out / "sfm")
    db = pycolmap.Database.open(out / "database.db")
    try:
        im = max(rec.images.values(), key=lambda i: i.num_points3D)
        kp = db.read_keypoints(db.read_image_with_name(im.name).image_id)
        desc = db.read_descriptors(db.read_image_with_name(im.name).image_id).data
        idx = [i for i, p in enumerate(im.points2D) if p.has_point3D()]
        np.testing.assert_allclose(np.array([im.points2D[i].xy for i in idx]), kp[idx, :2], atol=1e-4)
        assert desc.shape == (len(kp), 128)
    finally:
        db.close()

    # A run killed during extraction leaves a partial database.db.tmp and no record: the next run starts over.
    (out / "database.db.tmp").write_bytes(b"partial")
    (out / "database.db.stages.json").unlink()
    r2 = map_images(short_scene, out, poses_from=short_scene, matcher="vocabtree", progress=False)
    assert "extract" in r2.timings_s and not (out / "database.db.tmp").exists()
    # Two-view RANSAC runs on many threads, so the verified pairs (and the point count) differ run to run:
    # the restarted map is checked against the same geometry as the first, not against its count.
    assert r2.registered == r2.total == len(scene.train) and r2.num_points >= 0.8 * r.num_points
    assert np.percentile(reprojection_errors(load_map(out)), 95) < 1.0

    # Pairs from the known poses (what 'auto' picks for large scenes with --poses-from), on the same features.
    r3 = map_images(short_scene, out, poses_from=short_scene, matcher="poses", progress=False)
    assert "extract" not in r3.timings_s and "match" in r3.timings_s
    assert (out / "pairs_from_poses.txt").is_file() and r3.num_points >= 0.8 * r.num_points
    assert np.percentile(reprojection_errors(load_map(out)), 95) < 1.0

    # SIFT from the image's own size (first octave 0, hloc's setting) and fewer pose pairs: new features and
    # pairs (not the database's), recorded in map.json; points as precise; the baseline's queries follow.
    from sceneloc.benchmark.sift import SiftBaseline
    from sceneloc.errors import InputError
    from sceneloc.mapping.sfm import database_counts

    n_pairs = len((out / "pairs_from_poses.txt").read_text().splitlines())
    keypoints = database_counts(out / "database.db")["keypoints"]
    r4 = map_images(short_scene, out, poses_from=short_scene, matcher="poses", first_octave=0, pose_neighbours=3,
                    progress=False)
    assert "extract" in r4.timings_s and "match" in r4.timings_s
    m4 = load_map(out)
    assert m4.meta["options"]["first_octave"] == 0 and m4.meta["options"]["pose_neighbours"] == 3
    assert len((out / "pairs_from_poses.txt").read_text().splitlines()) < n_pairs
    assert database_counts(out / "database.db")["keypoints"] < keypoints  # no upsampled octave: fewer detections
    assert np.percentile(reprojection_errors(m4), 95) < 1.0
    assert SiftBaseline(out).first_octave == 0
    with pytest.raises(InputError, match="first-octave"):
        map_images(short_scene, out, poses_from=short_scene, first_octave=2, progress=False)


@pytest.mark.slow
@pytest.mark.skipif(not LUND.is_dir(), reason="../shared/data/lund is absent")
def test_real_photos_register(tmp_path):
    from sceneloc.mapping.build import map_images
    from sceneloc.mapping.map_folder import load_map

    r = map_images(LUND, tmp_path / "lund", max_image_size=800, progress=False)
    assert r.total == 29 and r.registered >= 28
    m = load_map(tmp_path / "lund")
    assert m.meta["undistorted"]  # SIMPLE_RADIAL by default: the trainer gets undistorted copies
    for im in m.images:
        if im.registered:
            assert im.path.is_file() and "images_undistorted" in str(im.path)
            assert cv2.imread(str(im.path)).shape[:2] == (im.height, im.width)
    assert np.median(reprojection_errors(m)) < 1.0


# --- bad input, through the CLI --------------------------------------------------------------------

def _texture(seed: int, w: int = 160, h: int = 120) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.resize(rng.integers(0, 256, (h // 4, w // 4, 3), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)


def test_too_few_images_and_non_images_are_reported(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), _texture(0))
    (folder / "notes.txt").write_text("not an image")
    (folder / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    r = run_cli(folder, tmp_path / "out")
    assert "skipped 2 of 3 files" in r.stderr
    assert_one_error_line(r, str(folder), "found 1 readable image", "at least 2")
    assert not (tmp_path / "out" / "map.json").exists()


def test_images_of_different_sizes_are_refused(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), _texture(0, 320, 240))
    cv2.imwrite(str(folder / "b.png"), _texture(1, 320, 240))
    cv2.imwrite(str(folder / "c.png"), _texture(2, 40, 30))
    assert_one_error_line(run_cli(folder, tmp_path / "out"), "3 images come in 2 sizes", "320x240 (2 images)")
    assert_one_error_line(run_cli(folder, tmp_path / "out", "--per-image-camera"), "differ wildly")


def test_unreconstructable_set_fails_without_a_map(tmp_path):
    folder = tmp_path / "noise"
    folder.mkdir()
    for i in range(4):  # unrelated textures: nothing to match
        cv2.imwrite(str(folder / f"{i}.png"), _texture(10 + i))
    r = run_cli(folder, tmp_path / "out", "--max-image-size", "160")
    assert_one_error_line(r, "could not be reconstructed", "of 4 images")
    assert not (tmp_path / "out" / "map.json").exists() and not (tmp_path / "out" / "sfm").exists()
    assert "[1/4]" in r.stdout and "[2/4]" in r.stdout  # progress lines for the stages that ran


def test_bad_options_are_one_line(tmp_path, short_scene):
    assert_one_error_line(run_cli(short_scene, tmp_path / "o", "--camera-model", "NOPE"), "NOPE")
    r = run_cli(short_scene, tmp_path / "o", "--intrinsics", "1,2,3")
    assert r.returncode == 2 and "fx,fy,cx,cy" in r.stderr
    assert_one_error_line(run_cli(tmp_path / "missing", tmp_path / "o"), "no such folder")


def test_camera_params_and_frame_names(short_scene):
    from sceneloc.errors import InputError
    from sceneloc.mapping.sfm import camera_params, reference_poses
    from sceneloc.scenes.sevenscenes import load_scene

    assert camera_params("SIMPLE_RADIAL", (640, 480), None, None) == ""  # unknown: COLMAP's prior
    assert [float(v) for v in camera_params("SIMPLE_RADIAL", (640, 480), 500.0, None).split(",")] == [500, 320, 240, 0]
    assert [float(v) for v in camera_params("PINHOLE", (640, 480), None, (500, 510, 321, 239)).split(",")] == \
        [500, 510, 321, 239]
    assert [float(v) for v in camera_params("OPENCV", (640, 480), None, (500, 510, 321, 239)).split(",")][:4] == \
        [500, 510, 321, 239]
    with pytest.raises(InputError, match="one focal length"):
        camera_params("SIMPLE_RADIAL", (640, 480), None, (500, 510, 320, 240))

    from sceneloc.geometry import invert_rigid, look_at
    from sceneloc.mapping.sfm import pose_pairs

    poses = {"a": look_at([0, 0, 1], [1, 0, 1]), "b": look_at([0.1, 0, 1], [1, 0.1, 1]),
             "c": look_at([0.05, 0, 1], [-1, 0, 1]), "d": look_at([3, 0, 1], [4, 0, 1])}
    pairs = pose_pairs({k: invert_rigid(v) for k, v in poses.items()}, neighbours=2)
    assert ("a", "b") in pairs and not any("c" in p for p in pairs)  # c looks the other way
    assert ("a", "d") in pairs or ("b", "d") in pairs  # d's nearest similar view, however far

    scene = load_scene(short_scene)
    test_frame = scene.test[3]
    names = ["seq-01/frame-000002.color.png", "frame-000002.color.png", "elsewhere/frame-000005.png", "other.png"]
    ref = reference_poses(names, scene)
    # seq-01 and seq-02 both have frame-000002: a bare file name is ambiguous; frame-000005 too.
    assert set(ref) == {"seq-01/frame-000002.color.png"}
    np.testing.assert_allclose(ref["seq-01/frame-000002.color.png"], scene.train[2].cam_from_world)
    assert test_frame.name.startswith("seq-02/")
