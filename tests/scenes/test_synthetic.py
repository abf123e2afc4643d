import cv2
import numpy as np
import pytest

from sceneloc.geometry import backproject_depth, project
from sceneloc.scenes.sevenscenes import load_scene


def warp_difference(scene, frame_a, frame_b, world_from_cam_a=None):
    """Median colour difference of frame a's pixels seen again in frame b, by a's depth and both poses."""
    rgb_a, rgb_b = scene.load_color(frame_a).astype(np.float32), scene.load_color(frame_b).astype(np.float32)
    depth_a, depth_b = scene.load_depth(frame_a), scene.load_depth(frame_b)
    X = backproject_depth(depth_a, scene.K, frame_a.world_from_cam if world_from_cam_a is None else world_from_cam_a)
    uv, z = project(scene.K, frame_b.cam_from_world, X.reshape(-1, 3))
    map_uv = (uv - 0.5).reshape(*depth_a.shape, 2).astype(np.float32)  # OpenCV pixel centres are integers
    warped = cv2.remap(rgb_b, map_uv[..., 0], map_uv[..., 1], cv2.INTER_LINEAR, borderValue=(-1, -1, -1))
    zb = cv2.remap(depth_b, map_uv[..., 0], map_uv[..., 1], cv2.INTER_NEAREST, borderValue=0)
    visible = (warped[..., 0] >= 0) & (np.abs(zb - z.reshape(depth_a.shape)) < 0.03) & (depth_a > 0)
    agree = visible & (np.abs(warped - rgb_a).max(-1) < 16)
    return float(np.median(np.abs(warped - rgb_a)[visible])) if visible.any() else 255.0, float(agree.mean())


def test_rendered_frames_agree_under_warp(tiny_scene):
    scene = load_scene(tiny_scene)
    a, b = scene.train[3], scene.train[4]
    diff, agree = warp_difference(scene, a, b)
    assert agree > 0.3, f"only {agree:.0%} of pixels agree"
    assert diff < 6.0, f"warped colours disagree (median |diff| {diff:.1f})"
    # the same check with a mirrored pose convention fails: the test can tell a wrong axis apart
    wrong = a.world_from_cam.copy()
    wrong[:3, 1] *= -1
    wrong[:3, 0] *= -1
    _, agree_wrong = warp_difference(scene, a, b, world_from_cam_a=wrong)
    assert agree_wrong < agree / 3


def test_scene_layout_and_metadata(tiny_scene):
    scene = load_scene(tiny_scene)
    assert len(scene.train) == 60 and len(scene.test) == 30
    assert scene.depth_registered and (scene.width, scene.height) == (160, 120)
    assert scene.K[0, 0] == pytest.approx(525 * 160 / 640)
    d = scene.load_depth(scene.test[0])
    assert (d > 0).mean() > 0.99 and 0.2 < d[d > 0].min() and d.max() < 6.0
    assert (tiny_scene / "seq-03" / "frame-000029.color.png").exists()


def test_train_and_test_paths_differ(tiny_scene):
    scene = load_scene(tiny_scene)
    c_train = np.array([f.world_from_cam[:3, 3] for f in scene.train])
    c_test = np.array([f.world_from_cam[:3, 3] for f in scene.test])
    nearest = np.linalg.norm(c_test[:, None] - c_train[None], axis=2).min(1)
    assert np.median(nearest) > 0.02  # a different path, not a copy of a training one


def test_seed_is_deterministic(tmp_path):
    from sceneloc.scenes.synthetic import synth_scene

    a = synth_scene(tmp_path / "a", frames=2, train_seqs=1, test_seqs=0, width=64, height=48, seed=7, progress=False)
    b = synth_scene(tmp_path / "b", frames=2, train_seqs=1, test_seqs=0, width=64, height=48, seed=7, progress=False)
    ia = cv2.imread(str(a / "seq-01" / "frame-000001.color.png"))
    ib = cv2.imread(str(b / "seq-01" / "frame-000001.color.png"))
    assert np.array_equal(ia, ib)


def test_parallel_rendering_gives_the_same_scene(tmp_path):
    from sceneloc.scenes.synthetic import synth_scene

    kw = dict(frames=30, train_seqs=1, test_seqs=1, width=48, height=32, seed=3, nuisance=True, progress=False)
    a = synth_scene(tmp_path / "a", workers=1, **kw)
    b = synth_scene(tmp_path / "b", workers=2, **kw)  # two processes, chunks of 25 frames
    for name in ("seq-01/frame-000027.color.png", "seq-02/frame-000003.color.png", "seq-02/frame-000029.depth.png"):
        ia, ib = (cv2.imread(str(p / name), cv2.IMREAD_UNCHANGED) for p in (a, b))
        assert ia is not None and ia.any() and np.array_equal(ia, ib), name
    assert (a / "seq-02/frame-000029.pose.txt").read_text() == (b / "seq-02/frame-000029.pose.txt").read_text()


def test_parallel_rendering_ends_its_workers_quietly(tmp_path):
    """Workers must exit on their own: a SIGTERM makes pycolmap's signal handler print a stack trace per worker."""
    import subprocess
    import sys

    code = (f"from sceneloc.scenes.synthetic import synth_scene; synth_scene({str(tmp_path / 's')!r}, frames=30, train_seqs=1, "
            "test_seqs=1, width=32, height=24, progress=False, workers=2)")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "SIGTERM" not in run.stderr and "Aborted" not in run.stderr, run.stderr[-2000:]
    assert (tmp_path / "s" / "seq-02" / "frame-000029.color.png").is_file()


def test_embree_and_numpy_ray_casters_agree():
    """The renderer's embree path (hit and depth from one embree query) against trimesh's pure-numpy caster."""
    from sceneloc.geometry import intrinsics_matrix, invert_rigid
    from sceneloc.scenes import synthetic as synth

    if not synth.trimesh.ray.has_embree:
        pytest.skip("embreex is not installed: the renderer uses the numpy caster only")
    room = synth.make_room(0)
    K = intrinsics_matrix(52.5, 52.5, 32, 24)
    cam_from_world = invert_rigid(synth.make_trajectory(1, 5, room)[2])
    rgb_e, depth_e = synth.render(room, K, cam_from_world, 64, 48)
    numpy_room = synth.make_room(0)
    numpy_room._caster = synth.trimesh.ray.ray_triangle.RayMeshIntersector(numpy_room.mesh)
    rgb_n, depth_n = synth.render(numpy_room, K, cam_from_world, 64, 48)
    both = (depth_e > 0) & (depth_n > 0)
    assert both.mean() > 0.98 and ((depth_e > 0) == (depth_n > 0)).mean() > 0.99
    assert np.median(np.abs(depth_e - depth_n)[both]) < 1e-5  # metres: the same surface, float32 precision
    same = (np.abs(rgb_e.astype(int) - rgb_n).max(-1) <= 2).mean()
    assert same > 0.97  # faces that meet at an edge may be picked differently by the two casters


def test_is_rendered_reuses_only_a_scene_with_the_same_parameters(tiny_scene, tmp_path):
    import shutil

    from sceneloc.scenes.synthetic import is_rendered

    assert is_rendered(tiny_scene, seed=3, frames_per_sequence=30, width=160, height=120)
    assert not is_rendered(tiny_scene, seed=4)
    assert not is_rendered(tmp_path / "absent")
    copy = tmp_path / "copy"
    shutil.copytree(tiny_scene, copy)
    (copy / "synth.json").write_text((copy / "synth.json").read_text().replace('"version": ', '"version": -', 1))
    assert not is_rendered(copy, seed=3)  # another renderer version
    (copy / "synth.json").write_text("{ damaged")
    assert not is_rendered(copy)


def test_supersampled_frames_are_the_larger_render_averaged(tmp_path):
    import cv2

    from sceneloc.scenes.synthetic import synth_scene

    big = load_scene(synth_scene(tmp_path / "big", frames=2, train_seqs=1, test_seqs=0, width=128, height=96,
                                 progress=False))
    small = load_scene(synth_scene(tmp_path / "small", frames=2, train_seqs=1, test_seqs=0, width=64, height=48,
                                   supersample=2, progress=False))
    np.testing.assert_allclose(small.K, big.K * [[0.5], [0.5], [1]])
    for fb, fs in zip(big.train, small.train):
        rgb = cv2.resize(big.load_color(fb), (64, 48), interpolation=cv2.INTER_AREA)
        assert np.abs(small.load_color(fs).astype(int) - rgb).max() <= 1
        # a stored depth is the surface at the stored pixel's centre: between the four samples around it
        d_small, d_big = small.load_depth(fs), big.load_depth(fb)
        valid = d_small > 0
        assert valid.mean() > 0.8
        blocks = d_big.reshape(48, 2, 64, 2)
        lo, hi = blocks.min(axis=(1, 3)), blocks.max(axis=(1, 3))
        assert np.all((d_small[valid] >= lo[valid] - 1e-3) & (d_small[valid] <= hi[valid] + 1e-3))
