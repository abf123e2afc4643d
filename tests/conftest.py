import os
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

# Tests run on 2 cores; keep torch from oversubscribing them.
os.environ.setdefault("OMP_NUM_THREADS", "2")


@pytest.fixture(scope="session")
def stairs_sample() -> Path:
    p = SHARED_DATA / "7scenes_stairs_sample"
    if not p.is_dir():
        pytest.skip("../shared/data/7scenes_stairs_sample is absent")
    return p


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    """A tiny synthetic scene (160x120, 2 train + 1 test sequences of 30 frames), rendered once."""
    from sceneloc.scenes.synthetic import synth_scene

    return synth_scene(tmp_path_factory.mktemp("synth") / "room", frames=30, train_seqs=2, test_seqs=1,
                       width=160, height=120, seed=3, progress=False)


@pytest.fixture(scope="session")
def kf_scene(tmp_path_factory) -> Path:
    """A synthetic room at 320x240 (2 train + 1 test sequences of 20 frames), for keyframes: ORB's 31-px patches
    need more than the 160x120 of ``tiny_scene``."""
    from sceneloc.scenes.synthetic import synth_scene

    return synth_scene(tmp_path_factory.mktemp("kf") / "room", frames=20, train_seqs=2, test_seqs=1,
                       width=320, height=240, seed=1, progress=False)


@pytest.fixture(scope="session")
def small_model(tiny_scene, tmp_path_factory) -> Path:
    """A small network fitted to the tiny scene (helpers.train_small_model), trained once for every test module."""
    import torch
    from helpers import train_small_model

    # one thread: the serve tests' session thresholds hold for the weights it gives; on two threads (1.3x faster
    # to train) the model came out different, and a session's prior stood on 1 of 11 frames instead of most
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return train_small_model(tiny_scene, tmp_path_factory.mktemp("model") / "small.pt")
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def kf_model(kf_scene, tmp_path_factory) -> Path:
    """An untrained network with keyframes of ``kf_scene``: every pose it gives comes from the keyframes (the
    network alone finds none), so a pose checks the keyframe path, and its precision the keyframes' depth."""
    import torch

    from sceneloc.network.model import SceneCoordNet, fuse_conv_bn
    from sceneloc.network.model_file import save_model
    from sceneloc.scenes.sevenscenes import load_scene
    from sceneloc.training.keyframes import build_keyframes

    scene = load_scene(kf_scene)
    arch = {"encoder_width": 8, "channels": 64, "head_hidden": 64}
    torch.manual_seed(0)
    net = SceneCoordNet(center=(0.0, 0.0, 1.0), scale=2.0, **arch).eval()
    kf = build_keyframes(kf_scene, fuse_conv_bn(net.encoder), scene.K, max_keyframes=20, progress=False)
    path = tmp_path_factory.mktemp("kf_model") / "kf.pt"
    save_model(path, net, {"arch": arch, "train_size": [scene.width, scene.height], "K": scene.K.tolist()},
               keyframes=kf)
    return path


# the smallest budget whose model localizes kf_scene's test frames ok within 2 cm (19 of 20 frames at seeds 0 and 1,
# 65 s on one thread of a busy 2-core AMD EPYC; 600 iterations left 8 of 20 unconfirmed)
TRAINED_KF_ITERATIONS = 1200


@pytest.fixture(scope="session")
def trained_kf_model(kf_scene, tmp_path_factory) -> Path:
    """The real trainer's model of ``kf_scene`` with its keyframes: its network agrees with the keyframes' poses, so
    poses pass the trust rules (:mod:`sceneloc.localization.trust`) and tests can check them against ground truth.
    One thread, so that its weights do not depend on the machine's cores."""
    import sceneloc

    path = tmp_path_factory.mktemp("trained_kf") / "room.pt"
    sceneloc.train(kf_scene, path, minutes=None, iterations=TRAINED_KF_ITERATIONS, seed=0, crop=64, batch=8,
                   device="cpu", threads=1, progress=False)
    return path
