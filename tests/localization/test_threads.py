"""One Localizer called from several threads at once (as a service's workers call it): the same poses as serial
calls, the process's BLAS limit as before afterwards, and the lazily built parts built once."""
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

from sceneloc.localization import lens
from sceneloc.localization.lens import MapCamera
from sceneloc.localization.localizer import Localizer
from sceneloc.network import model_file
from sceneloc.scenes.sevenscenes import load_scene

THREADS, QUERIES = 4, 25


def _openblas_threads() -> list[int]:
    return [p["num_threads"] for p in threadpool_info() if p["internal_api"] == "openblas"]


def _counted(monkeypatch, module, name: str) -> list[int]:
    """``module.name`` replaced by itself counting its calls, slowed down so that racing threads overlap."""
    calls, real = [], getattr(module, name)

    def slow(*args, **kwargs):
        calls.append(1)
        time.sleep(0.2)
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, slow)
    return calls


def test_four_threads_give_the_serial_poses_and_leave_blas_as_it_was(small_model, tiny_scene, monkeypatch):
    scene = load_scene(tiny_scene)
    frames = [scene.load_color(f) for f in (scene.train + scene.test)[::3][:QUERIES]]
    builds = _counted(monkeypatch, model_file, "fuse_conv_bn")  # inference_net, built at the first query
    loc = Localizer(small_model, device="cpu", precision="fp32")
    with threadpool_limits(2, user_api="blas"):  # a limit other than the queries' one, so a leak shows
        before = _openblas_threads()
        assert before and set(before) == {2}

        def run(_):
            return [loc.localize(rgb, K=scene.K, name=str(i)) for i, rgb in enumerate(frames)]

        with ThreadPoolExecutor(THREADS) as pool:
            threaded = list(pool.map(run, range(THREADS)))
        after = _openblas_threads()
    assert after == before
    assert len(builds) == 1  # four threads met the unbuilt inference_net at once, one built it
    serial = run(None)
    assert sum(r.ok for r in serial) >= QUERIES // 2  # poses to compare, not only failures
    for results in threaded:
        for a, b in zip(serial, results):
            assert (a.status, a.reason, a.inliers, a.network_agreement) == (b.status, b.reason, b.inliers,
                                                                            b.network_agreement)
            if a.ok:
                assert np.abs(a.cam_from_world - b.cam_from_world).max() <= 1e-9


def test_a_lens_is_built_once_by_threads_that_meet_it_at_once(monkeypatch):
    builds = _counted(monkeypatch, lens, "undistortion_maps")
    cam = MapCamera("OPENCV", 64, 48, [50.0, 50.0, 32.0, 24.0, -0.2, 0.05, 0.0, 0.0])
    rgb = np.full((48, 64, 3), 128, np.uint8)
    gate = threading.Barrier(THREADS)

    def run(_):
        gate.wait()
        return cam.undistort(rgb)

    with ThreadPoolExecutor(THREADS) as pool:
        out = list(pool.map(run, range(THREADS)))
    assert len(builds) == 1 and all(np.array_equal(out[0], o) for o in out)

