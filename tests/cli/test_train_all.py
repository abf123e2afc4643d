"""`sceneloc train-all` one scene after another: a model per good scene, a bad scene reported with its reason."""
import json
import shutil
import subprocess
import sys

from sceneloc.network.model_file import describe_model
from sceneloc.scenes.synthetic import synth_scene


def test_train_all_serial_with_a_bad_scene(tmp_path):
    data = tmp_path / "data"
    synth_scene(data / "good", frames=8, train_seqs=1, test_seqs=1, width=160, height=120, progress=False, workers=1)
    shutil.copytree(data / "good", data / "bad")
    (data / "bad" / "TrainSplit.txt").write_text("sequence7\n")
    r = subprocess.run([sys.executable, "-m", "sceneloc", "train-all", str(data), str(tmp_path / "models"),
                        "--iterations", "2", "--device", "cpu", "--quiet"], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr[-2000:]
    err = r.stderr.strip().splitlines()
    assert err[0].startswith("sceneloc: scene bad failed:") and "TrainSplit.txt: lists seq-07" in err[0]
    assert err[-1] == "sceneloc: error: 1 of 2 scenes failed (see above)"
    summary = json.loads((tmp_path / "models" / "train_all.json").read_text())
    assert summary["scenes"]["good"]["status"] == "ok" and summary["scenes"]["good"]["iterations"] >= 2
    assert summary["scenes"]["bad"]["status"] == "failed" and summary["cluster"] is None
    assert describe_model(tmp_path / "models" / "good.pt")  # a readable model file
    assert not (tmp_path / "models" / "bad.pt").exists()
