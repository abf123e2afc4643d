"""scripts/setup_cambridge.py and scripts/setup_12scenes.py against a loopback HTTP server serving small archives
of synthetic scenes written in each layout."""
from __future__ import annotations

import importlib.util
import io
import zipfile
from pathlib import Path

import numpy as np
import pytest
from test_setup_7scenes import Server

from sceneloc.scenes.cambridge import write_cambridge
from sceneloc.scenes.detect import list_scenes, load_scene
from sceneloc.scenes.sevenscenes import load_scene as load_7scenes
from sceneloc.scenes.twelvescenes import write_twelve

SCRIPTS = Path(__file__).resolve().parents[2] / "scripts"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


setup_cambridge = _script("setup_cambridge")
setup_12scenes = _script("setup_12scenes")


def _zip_folder(folder: Path, prefix: str, inner_rooms: bool = False) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, f"{prefix}/{p.relative_to(folder).as_posix()}")
    return buf.getvalue()


@pytest.fixture(scope="module")
def small(tiny_scene):
    """The tiny scene cut to 4 frames per sequence (archives stay small)."""
    scene = load_7scenes(tiny_scene)
    scene.train, scene.test = [f for f in scene.train if int(f.name[-6:]) < 4], scene.test[:4]
    return scene


@pytest.fixture(scope="module")
def cambridge_zip(small, tmp_path_factory):
    folder = write_cambridge(small, tmp_path_factory.mktemp("c") / "ShopFacade")
    return _zip_folder(folder, "ShopFacade")


@pytest.fixture(scope="module")
def twelve_zip(small, tmp_path_factory):
    root = tmp_path_factory.mktemp("t")
    write_twelve(small, root / "apt9" / "kitchen")
    write_twelve(small, root / "apt9" / "living")
    (root / "apt9" / "README.txt").write_text("rooms of a test flat\n")
    return _zip_folder(root / "apt9", "apt9")


def _cam(dest: Path, url: str, *extra: str) -> int:
    return setup_cambridge.main([str(dest), "--scenes", "ShopFacade", "--base-url", url, "--retry-wait", "0.05",
                                 "--timeout", "5", "--quiet", *extra])


def _twelve(dest: Path, url: str, *extra: str) -> int:
    return setup_12scenes.main([str(dest), "--buildings", "apt9", "--base-url", url, "--retry-wait", "0.05",
                                "--timeout", "5", "--quiet", *extra])


def test_cambridge_resumes_verifies_and_reads_back(small, cambridge_zip, tmp_path):
    with Server({"ShopFacade.zip": cambridge_zip}, ranges=True, drop_first_after=len(cambridge_zip) // 2) as srv:
        assert _cam(tmp_path / "cam", srv.url) == 0
        assert srv.requests[1] == ("/ShopFacade.zip", f"bytes={len(cambridge_zip) // 2}-")
        n = len(srv.requests)
        assert _cam(tmp_path / "cam", srv.url) == 0 and len(srv.requests) == n  # set up already: no download
    assert [p.name for p in list_scenes(tmp_path / "cam")] == ["ShopFacade"]
    scene = load_scene(tmp_path / "cam" / "ShopFacade")
    assert len(scene.train) == 8 and len(scene.test) == 4
    for a, b in zip(scene.train + scene.test, small.train + small.test):
        np.testing.assert_allclose(a.world_from_cam, b.world_from_cam, atol=1e-6)


def test_cambridge_archive_missing_an_image_fails_cleanly(cambridge_zip, tmp_path, capsys):
    src = zipfile.ZipFile(io.BytesIO(cambridge_zip))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for info in src.infolist():
            if info.filename != "ShopFacade/seq3/frame00002.png":
                zf.writestr(info, src.read(info))
    with Server({"ShopFacade.zip": buf.getvalue()}, ranges=True) as srv:
        assert _cam(tmp_path / "cam", srv.url) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dataset_test.txt:5: image seq3/frame00002.png is not in the archive" in err[0], err
    assert not (tmp_path / "cam" / "ShopFacade").exists()
    assert not list((tmp_path / "cam").glob(".ShopFacade.unpack-*"))


def test_cambridge_default_url_uses_the_repository_handles():
    assert setup_cambridge.scene_url(setup_cambridge.BASE_URL, "KingsCollege").endswith("/1810/251342/KingsCollege.zip")
    assert setup_cambridge.scene_url("http://mirror/x/", "KingsCollege") == "http://mirror/x/KingsCollege.zip"


@pytest.mark.parametrize("inner", [False, True])
def test_12scenes_unpacks_rooms_as_building_room(small, twelve_zip, tmp_path, inner):
    data = twelve_zip
    if inner:  # a mirror that packs each room again: apt9/kitchen.zip inside apt9.zip
        src = zipfile.ZipFile(io.BytesIO(twelve_zip))
        rooms: dict[str, io.BytesIO] = {}
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as outer:
            for info in src.infolist():
                parts = info.filename.split("/")
                if len(parts) > 2:
                    rooms.setdefault(parts[1], io.BytesIO())
                    with zipfile.ZipFile(rooms[parts[1]], "a") as z:
                        z.writestr("/".join(parts[1:]), src.read(info))
            for room, b in rooms.items():
                outer.writestr(f"apt9/{room}.zip", b.getvalue())
        data = buf.getvalue()
    with Server({"apt9.zip": data}, ranges=True) as srv:
        assert _twelve(tmp_path / "12", srv.url) == 0
        n = len(srv.requests)
        assert _twelve(tmp_path / "12", srv.url) == 0 and len(srv.requests) == n
    assert [p.name for p in list_scenes(tmp_path / "12")] == ["apt9_kitchen", "apt9_living"]
    scene = load_scene(tmp_path / "12" / "apt9_living")
    assert len(scene.test) == 4 and len(scene.train) == 8 and scene.train_has_depth
    for a, b in zip(scene.test + scene.train, small.test + small.train):
        np.testing.assert_allclose(a.world_from_cam, b.world_from_cam, atol=1e-6)


def test_12scenes_bad_split_fails_cleanly(twelve_zip, tmp_path, capsys):
    src = zipfile.ZipFile(io.BytesIO(twelve_zip))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for info in src.infolist():
            body = src.read(info)
            if info.filename == "apt9/living/split.txt":
                body = b"sequence0 frames=4\n"
            zf.writestr(info, body)
    with Server({"apt9.zip": buf.getvalue()}, ranges=True) as srv:
        assert _twelve(tmp_path / "12", srv.url) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "apt9/living/split.txt:1" in err[0], err
    assert not list((tmp_path / "12").glob("apt9_*")), "no room of a failed building is left behind"
