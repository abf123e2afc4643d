"""A model in memory localizes as its file would (Localizer.from_model, model_in_memory), and model discovery
takes complete model files only, by content (network/model_file.py's complete_model_files, selection's
model_files)."""
import cv2
import numpy as np
import pytest
import torch

from sceneloc.errors import InputError
from sceneloc.localization.localizer import Localizer
from sceneloc.localization.selection import model_files
from sceneloc.network import int8
from sceneloc.network.model import fuse_conv_bn, normalise_gray
from sceneloc.network.model_file import load_model, model_file_problem, model_in_memory, save_model
from sceneloc.scenes.sevenscenes import load_scene


def _perturbed(small_model, tiny_scene):
    """small_model's network with fp32 weights that fp16 does not hold (as a training's are), and an int8 record."""
    model = load_model(small_model)
    net, meta = model.net, dict(model.meta)
    torch.manual_seed(0)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1e-4 * torch.randn_like(p) * p.abs().mean())
    if int8.available():
        scene = load_scene(tiny_scene)
        views = [torch.from_numpy(normalise_gray(cv2.cvtColor(scene.load_color(f), cv2.COLOR_RGB2GRAY)))[None, None]
                 for f in scene.train[::10]]
        meta["int8"] = int8.calibrate(fuse_conv_bn(net.encoder), views)
    return net, meta


def test_a_model_in_memory_localizes_as_its_file(small_model, tiny_scene, tmp_path):
    net, meta = _perturbed(small_model, tiny_scene)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    path = tmp_path / "m.pt"
    save_model(path, net, meta)
    from_file = Localizer(path, device="cpu")
    in_memory = Localizer.from_model(model_in_memory(net, meta), device="cpu")
    assert in_memory.precision == from_file.precision == ("int8" if int8.available() else "fp32")
    scene = load_scene(tiny_scene)
    oks = 0
    for f in scene.test[::6]:
        a, b = from_file.localize(f.color_path), in_memory.localize(f.color_path)
        assert (a.status, a.inliers, a.reason) == (b.status, b.inliers, b.reason)
        if a.ok:
            oks += 1
            assert np.array_equal(a.cam_from_world, b.cam_from_world)
    assert oks  # the comparison saw poses, not only failures
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())  # the training's net untouched
    assert list(tmp_path.iterdir()) == [path]


def _folder(small_model, tmp_path):
    folder = tmp_path / "models"
    folder.mkdir()
    data = small_model.read_bytes()
    (folder / "room.pt").write_bytes(data)
    (folder / "cut.pt").write_bytes(data[:len(data) // 2])  # a copy cut short
    (folder / "room.pt.validate.pt").write_bytes(data)  # an interrupted older training's side file
    (folder / "room.pt.ckpt").write_bytes(data[:100])
    (folder / "notes.txt").write_text("not a model, not named like one")
    return folder


def test_selection_takes_complete_models_only_and_names_the_others(small_model, tmp_path, capsys):
    folder = _folder(small_model, tmp_path)
    assert model_files(folder) == {"room": folder / "room.pt"}
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 3 and all(line.startswith("sceneloc: warning: ") for line in err)
    said = {line.split(": ")[2]: line for line in err}
    assert set(said) == {str(folder / n) for n in ("cut.pt", "room.pt.validate.pt", "room.pt.ckpt")}
    assert "not a sceneloc model file" in said[str(folder / "cut.pt")]
    assert "validation copy" in said[str(folder / "room.pt.validate.pt")]
    assert "checkpoint" in said[str(folder / "room.pt.ckpt")]
    (folder / "room.pt").unlink()
    with pytest.raises(InputError) as e:
        model_files(folder)
    assert "no model files (complete" in str(e.value) and "\n" not in str(e.value)


def test_a_file_is_a_model_by_content(small_model, tmp_path):
    assert model_file_problem(small_model) == ""
    fake = tmp_path / "fake.pt"
    torch.save({"format": "sceneloc-model", "version": 1, "meta": {"arch": {}}, "state_dict": {}}, fake)
    assert "not a complete model file" in model_file_problem(fake)
    fake.write_bytes(b"")
    assert model_file_problem(fake).startswith("not a sceneloc model file")
