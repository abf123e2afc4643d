"""Many scenes on a real local Ray cluster: the same pose files as a serial run, a killed worker retried and
resumed from its checkpoint, a bad scene reported while the other finishes (CLI through the cluster's address)."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from sceneloc.benchmark.cluster import TASK_FILE, cores_per_task
from sceneloc.benchmark.run import run_benchmark
from sceneloc.errors import InputError
from sceneloc.network.model_file import read_model_payload
from sceneloc.scenes.synthetic import synth_scene

ROOM = dict(frames=12, train_seqs=2, test_seqs=1, width=160, height=120, progress=False, workers=1)


@pytest.fixture(scope="module")
def cluster():
    """A Ray cluster of this machine with 2 CPUs (so 2 one-core tasks run side by side); always shut down. Only the
    tests that take it skip where ray is absent: the pure ones run anyway."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def two_rooms(tmp_path_factory):
    root = tmp_path_factory.mktemp("many") / "data"
    synth_scene(root / "room_a", seed=21, **ROOM)
    synth_scene(root / "room_b", seed=22, layout="cambridge", **ROOM)  # no depth: trains on the sift triangulation
    return root


def _poses(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        name, *v = line.split()
        out[name] = np.array([float(x) for x in v])
    return out


def test_cores_per_task():
    info = {"cpus": 8, "node_cpus": [4, 4]}
    assert cores_per_task(info, 2, None) == 4 and cores_per_task(info, 3, None) == 2
    assert cores_per_task(info, 20, None) == 1 and cores_per_task(info, 1, None) == 4  # one node's worth at most
    with pytest.raises(InputError, match="largest node"):
        cores_per_task(info, 2, 6)


@pytest.mark.slow
def test_cluster_run_gives_the_serial_run_s_pose_files(cluster, two_rooms, tmp_path):
    # 100 steps: the models are compared weight for weight below, so the test does not need the few poses that the
    # trust rules let a short model keep (after 100, 150 and 200 steps room_a kept 2, 6 and 2 of 12 on an AVX2 CPU)
    kw = dict(minutes=None, iterations=100, device="cpu", progress=False, parallel=False)
    serial = run_benchmark(two_rooms, tmp_path / "serial", **kw)
    # 2 cores a task, as the serial run trained with: the same arithmetic, so the same models and poses
    ray_run = run_benchmark(two_rooms, tmp_path / "ray", cluster="local", cores_per_scene=2, **kw)
    assert set(ray_run) == set(serial) and set(ray_run["config"]) == set(serial["config"])
    assert ray_run["config"]["cluster"]["cores_per_scene"] == 2 and serial["config"]["cluster"] is None
    assert list(ray_run["scenes"]) == list(serial["scenes"]) == ["room_a", "room_b"]
    assert ray_run["failed_scenes"] == {} and set(ray_run["average"]) == set(serial["average"])
    files = sorted(p.name for p in (tmp_path / "serial").glob("poses_*.txt"))
    assert files == sorted(p.name for p in (tmp_path / "ray").glob("poses_*.txt")) and len(files) == 6
    for name in files:
        a, b = _poses(tmp_path / "serial" / name), _poses(tmp_path / "ray" / name)
        if name == "poses_room_a_sift.txt":
            assert a, f"{name}: nothing localized, nothing compared"
        if name.startswith("poses_room_a_sceneloc"):  # depth-trained with a fixed seed: bit for bit
            assert set(a) == set(b), name
            for k in a:
                np.testing.assert_allclose(a[k], b[k], atol=1e-9, err_msg=f"{name} {k}")
            continue
        # pycolmap's RANSAC (the sift map's verification, the sift queries, room_b's triangulation that its
        # sceneloc model trains on) draws differently from run to run, serial or not: the same poses within 2 cm
        # (a 200-step model on 12 depthless views may localize nothing in either run)
        both = set(a) & set(b)
        # (one frame either way: with a few poses, whether a borderline frame is trusted is RANSAC's draw)
        assert max(len(a), len(b)) - len(both) <= max(1, 0.2 * max(len(a), len(b))), (name, len(a), len(b))
        if both:
            assert np.median([np.linalg.norm(a[k][4:] - b[k][4:]) for k in both]) < 0.02, name
    # depth-trained with a fixed seed on as many threads: the same weights, bit for bit
    weights = [read_model_payload(tmp_path / run / "models" / "room_a.pt")["state_dict"] for run in ("serial", "ray")]
    assert set(weights[0]) == set(weights[1]) and len(weights[0]) > 10
    for k, w in weights[0].items():
        assert torch.equal(w, weights[1][k]), k
    for scene in ("room_a", "room_b"):  # the model came back to the driver and was written where a serial run puts it
        assert (tmp_path / "ray" / "models" / f"{scene}.pt").read_bytes() == \
            (tmp_path / "ray" / "work" / scene / "model" / f"{scene}.pt").read_bytes()


@pytest.mark.slow
def test_a_worker_killed_during_training_is_retried_and_resumes(cluster, two_rooms, tmp_path):
    out = tmp_path / "run"
    ckpt = out / "work" / "room_a" / "model" / "room_a.pt.ckpt"
    result: dict = {}

    def run():
        result["report"] = run_benchmark(two_rooms, out, scenes=["room_a"], methods=("sceneloc",), minutes=None,
                                         iterations=200, device="cpu", progress=False, cluster="local",
                                         cores_per_scene=1, train_options={"checkpoint_minutes": 0.01})

    t = threading.Thread(target=run)
    t.start()
    deadline = time.monotonic() + 240
    while not ckpt.exists() and time.monotonic() < deadline and t.is_alive():
        time.sleep(0.2)
    assert ckpt.exists(), "training never checkpointed"
    task = json.loads((out / "work" / "room_a" / TASK_FILE).read_text())
    os.kill(task["pid"], signal.SIGKILL)  # the worker dies mid-training
    t.join(timeout=400)
    assert not t.is_alive()
    report = result["report"]
    assert json.loads((out / "work" / "room_a" / TASK_FILE).read_text())["attempt"] == 2
    assert report["failed_scenes"] == {} and list(report["scenes"]) == ["room_a"]
    notes = " ".join(report["notes"])
    assert "attempt 2" in notes and "resumed from its checkpoint" in notes
    assert report["scenes"]["room_a"]["sceneloc"]["frames"] == 12
    assert not ckpt.exists()  # a finished training removes its checkpoint
    assert (out / "models" / "room_a.pt").exists() and (out / "report.md").exists()


@pytest.mark.slow
def test_a_bad_scene_fails_alone_through_the_cli_and_an_address(cluster, two_rooms, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(two_rooms / "room_a", data / "room_a")
    shutil.copytree(two_rooms / "room_a", data / "broken")
    (data / "broken" / "TestSplit.txt").write_text("sequence9\n")
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "sceneloc", "benchmark", str(data), "--out", str(out), "--methods", "sift",
                        "--cluster", cluster, "--cores-per-scene", "1", "--quiet"], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr[-2000:]
    report = json.loads((out / "report.json").read_text())
    assert list(report["scenes"]) == ["room_a"] and report["scenes"]["room_a"]["sift"]["frames"] == 12
    assert "TestSplit.txt: lists seq-09" in report["failed_scenes"]["broken"]
    err = r.stderr.strip().splitlines()
    assert any(line.startswith("sceneloc: scene broken failed:") for line in err)
    assert err[-1].startswith("sceneloc: error: 1 of 2 scenes failed")
    assert "Failed scenes" in (out / "report.md").read_text()
