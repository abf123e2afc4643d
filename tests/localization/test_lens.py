"""Queries through the map's lens: photos of a distorted camera are undistorted as mapping undistorted the training
images (pycolmap's camera models), or with OpenCV coefficients from the command line."""
import shutil

import cv2
import numpy as np
import pycolmap
import pytest

from sceneloc.errors import InputError
from sceneloc.geometry import pose_error
from sceneloc.localization.lens import MapCamera, camera_for_size, undistort_opencv
from sceneloc.localization.localizer import Localizer
from sceneloc.localization.queries import parse_intrinsics
from sceneloc.mapping.build import map_images
from sceneloc.network.model_file import read_model_payload
from sceneloc.scenes.sevenscenes import load_scene
from sceneloc.training.trainer import train

DIST = np.array([-0.28, 0.08, 0.002, -0.001])  # OpenCV k1, k2, p1, p2: a strong wide-angle barrel


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 6 + 1, w // 6 + 1, 3)).astype(np.uint8)
    return cv2.GaussianBlur(cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC), (0, 0), 1.0)


def _distort(rgb: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """The photo a lens with OpenCV coefficients ``dist`` would take of the pinhole image ``rgb`` (K in COLMAP's
    pixel convention): each distorted pixel samples the pinhole image where OpenCV undistorts it to."""
    h, w = rgb.shape[:2]
    K_cv = K.copy()
    K_cv[:2, 2] -= 0.5
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    und = cv2.undistortPoints(np.c_[u.ravel(), v.ravel()][:, None], K_cv, dist, P=K_cv).reshape(h, w, 2)
    return cv2.remap(rgb, und[..., 0].astype(np.float32), und[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REFLECT101)


@pytest.mark.parametrize("model, params", [("SIMPLE_RADIAL", [150.0, 80.0, 60.0, -0.12]),
                                           ("OPENCV", [150.0, 148.0, 81.0, 59.0, *DIST])])
def test_map_camera_undistorts_as_pycolmap_does(model, params):
    """The remap table gives pycolmap's own undistorted image and camera, pixel for pixel."""
    rgb = _texture(120, 160)
    cam = MapCamera(model, 160, 120, params)
    ref_bitmap, ref_cam = pycolmap.undistort_image(pycolmap.UndistortCameraOptions(), pycolmap.Bitmap.from_array(rgb),
                                                   pycolmap.Camera(model=model, width=160, height=120, params=params))
    ref = ref_bitmap.to_array()
    out = cam.undistort(rgb)
    assert out.shape == ref.shape and cam.undistorted_size == (ref_cam.width, ref_cam.height)
    assert np.allclose(cam.K, ref_cam.calibration_matrix())
    diff = np.abs(out.astype(int) - ref.astype(int))[2:-2, 2:-2]  # the border rows are sampled half outside
    assert np.median(diff) <= 1 and diff.mean() < 1.5, (np.median(diff), diff.mean())


def test_undistortion_undoes_the_lens():
    """A pinhole image photographed through OpenCV's lens model comes back by both ways of undistorting it."""
    K = np.array([[150.0, 0, 80.0], [0, 150.0, 60.0], [0, 0, 1]])
    rgb = _texture(120, 160, seed=1)
    raw = _distort(rgb, K, DIST)
    assert np.abs(raw.astype(int) - rgb).mean() > 10  # the lens moves the image a lot
    back = undistort_opencv(raw, K, DIST)[10:-10, 10:-10]
    assert np.abs(back.astype(int) - rgb[10:-10, 10:-10]).mean() < 3
    cam = MapCamera("OPENCV", 160, 120, [150.0, 150.0, 80.0, 60.0, *DIST])
    und = cam.undistort(raw)  # another size and principal point: compare through the pinhole projection
    Ku = cam.K
    ys, xs = np.mgrid[20:100:7, 25:135:7]
    xu, yu = (xs + 0.5 - 80.0) / 150.0 * Ku[0, 0] + Ku[0, 2] - 0.5, (ys + 0.5 - 60.0) / 150.0 * Ku[1, 1] + Ku[1, 2] - 0.5
    sampled = cv2.remap(und, xu.astype(np.float32), yu.astype(np.float32), cv2.INTER_LINEAR)
    assert np.abs(sampled.astype(int) - rgb[ys, xs]).mean() < 3


def test_intrinsics_take_opencv_coefficients():
    K, dist = parse_intrinsics("500,500,320,240")
    assert dist is None and K[0, 0] == 500
    K, dist = parse_intrinsics("500,501,320,240,-0.1,0.01,0.001,0.002")
    assert np.allclose(dist, [-0.1, 0.01, 0.001, 0.002]) and K[1, 1] == 501
    assert len(parse_intrinsics("500,500,320,240,-0.1,0,0,0,0.02")[1]) == 5
    for bad in ("500,500,320", "500,500,320,240,0.1", "500,500,320,240,a,0,0,0"):
        with pytest.raises(InputError, match="--intrinsics"):
            parse_intrinsics(bad)


def test_the_camera_of_a_photo_is_the_one_of_its_size():
    a, b = MapCamera("SIMPLE_RADIAL", 640, 480, [500, 320, 240, 0.1], 10), MapCamera("PINHOLE", 640, 480,
                                                                                     [500, 500, 320, 240], 30)
    assert camera_for_size([a, b], 640, 480) is b and camera_for_size([a, b], 480, 640) is None


@pytest.fixture(scope="module")
def distorted_scene(tiny_scene, tmp_path_factory):
    """The tiny room photographed through a strong lens (OpenCV's model, DIST): same poses, same names."""
    out = tmp_path_factory.mktemp("lens") / "room"
    shutil.copytree(tiny_scene, out)
    scene = load_scene(out)
    for f in scene.train + scene.test:
        cv2.imwrite(str(f.color_path), cv2.cvtColor(_distort(scene.load_color(f), scene.K, DIST), cv2.COLOR_RGB2BGR))
    return out


@pytest.mark.slow
def test_photos_of_the_mapped_lens_localize_through_it(tiny_scene, distorted_scene, tmp_path):
    """Map the distorted photos with their known lens and poses, train briefly, localize raw distorted training
    photos: through the map's lens the poses agree with the ground truth; taken as pinhole photos (with the
    lens's pinhole K) far less."""
    scene = load_scene(tiny_scene)
    K = scene.K
    map_images(distorted_scene, tmp_path / "map", poses_from=tiny_scene, progress=False,
               intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2], *DIST))
    r = train(tmp_path / "map", tmp_path / "m.pt", minutes=None, iterations=400, crop=64, scale=1.0, progress=False,
              device="cpu")
    cameras = read_model_payload(r.model_path)["meta"]["cameras"]
    assert len(cameras) == 1 and cameras[0]["model"] == "OPENCV" and np.allclose(cameras[0]["params"][4:], DIST)
    raw = load_scene(distorted_scene)
    errors = {}
    for lens in ("auto", "none"):
        loc = Localizer(r.model_path, device="cpu", lens=lens)
        dt = []
        for f in raw.train[::6]:
            # an array, so no scene intrinsics come with it; without the lens, the pinhole K of the lens
            res = loc.localize(raw.load_color(f), name=f.name, K=None if lens == "auto" else K)
            assert (res.lens is not None) == (lens == "auto")
            assert res.intrinsics_source == ("map" if lens == "auto" else "given")
            gt = next(g for g in scene.train if g.name == f.name)
            dt.append(pose_error(res.cam_from_world, gt.cam_from_world)[0] if res.ok else np.inf)
        errors[lens] = np.array(dt)
    print({k: np.round(v * 100, 2) for k, v in errors.items()}, "cm (through the lens / not)")
    assert np.median(errors["auto"]) < 0.02, errors["auto"]
    assert np.median(errors["none"]) > 5 * np.median(errors["auto"]), errors


def test_camera_map_needs_a_map_camera(distorted_scene, tmp_path):
    """--camera map on a model without map cameras (trained on a scene) fails the image with one clear line."""
    r = train(distorted_scene, tmp_path / "s.pt", minutes=None, iterations=2, crop=64, scale=1.0, progress=False,
              device="cpu", keyframes=0)
    res = Localizer(r.model_path, device="cpu", lens="map").localize(load_scene(distorted_scene).test[0].color_path)
    assert not res.ok and res.bad_input and "--camera map" in res.reason
    with pytest.raises(InputError, match="camera 'fisheye'"):
        Localizer(r.model_path, device="cpu", lens="fisheye")
