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
