"""MapConfig is map_images' options' one home: every field is a ``sceneloc map`` flag with the field's default and
choices, the command hands every field to map_images, and map_images takes keywords and a config alike."""
import dataclasses

import pytest

import sceneloc
from sceneloc.cli import map as map_cli
from sceneloc.cli.common import Parser, config_values
from sceneloc.cli.main import main as cli_main
from sceneloc.mapping import build
from sceneloc.mapping.config import MapConfig

# the flags `sceneloc map` had before its options moved into MapConfig: their names stay
MAP_FLAGS = {"camera_model": ["--camera-model"], "focal": ["--focal"], "intrinsics": ["--intrinsics"],
             "single_camera": ["--single-camera", "--per-image-camera"], "matcher": ["--matcher"],
             "max_image_size": ["--max-image-size"], "max_features": ["--max-features"],
             "first_octave": ["--first-octave"], "mapper": ["--mapper"], "align_to": ["--align-to"],
             "poses_from": ["--poses-from"], "pose_neighbours": ["--pose-neighbours"],
             "min_registered": ["--min-registered"]}


def _parser():
    sub = Parser(prog="sceneloc").add_subparsers(dest="command")
    map_cli.add_parser(sub)
    return sub.choices["map"]


def test_every_field_is_a_map_flag_with_its_default():
    p = _parser()
    args = p.parse_args(["IMAGES", "OUT"])
    flags: dict[str, list[str]] = {}
    for a in p._actions:
        flags.setdefault(a.dest, []).extend(a.option_strings)
    by_flag = {s: a for a in p._actions for s in a.option_strings}
    assert set(MAP_FLAGS) == {f.name for f in dataclasses.fields(MapConfig)}
    for f in dataclasses.fields(MapConfig):
        assert getattr(args, f.name) == f.default, f.name
        assert sorted(flags[f.name]) == sorted(MAP_FLAGS[f.name]), f.name
        action = by_flag[MAP_FLAGS[f.name][0]]
        assert action.help == f.metadata["help"], f.name
        if f.metadata.get("choices"):
            assert list(action.choices) == list(f.metadata["choices"]), f.name
    assert MapConfig(**config_values(args, MapConfig)) == MapConfig()
    assert sceneloc.MapConfig is MapConfig


def test_flags_fill_the_config():
    args = _parser().parse_args(["IMAGES", "OUT", "--intrinsics", "500,510,320,240", "--per-image-camera",
                                 "--matcher", "poses", "--first-octave", "0", "--mapper", "global",
                                 "--poses-from", "scene", "--pose-neighbours", "4", "--min-registered", "0.5"])
    assert MapConfig(**config_values(args, MapConfig)) == MapConfig(
        intrinsics=(500.0, 510.0, 320.0, 240.0), single_camera=False, matcher="poses", first_octave=0,
        mapper="global", poses_from="scene", pose_neighbours=4, min_registered=0.5)
    with pytest.raises(SystemExit):  # the command line's own parsing of the intrinsics text stays
        _parser().parse_args(["IMAGES", "OUT", "--intrinsics", "500,510,320"])
    with pytest.raises(SystemExit):  # --focal and --intrinsics exclude each other
        _parser().parse_args(["IMAGES", "OUT", "--intrinsics", "500,510,320,240", "--focal", "500"])


@pytest.fixture
def calls(monkeypatch):
    """map_images' arguments to its worker, which builds nothing here."""
    seen = []
    monkeypatch.setattr(build, "_map_images", lambda *a: seen.append(a))
    return seen


def test_keywords_and_a_config_give_map_images_the_same_options(calls):
    build.map_images("IMAGES", "OUT")
    defaults = calls.pop()
    fields = [f.name for f in dataclasses.fields(MapConfig)]
    assert list(defaults[2:-1]) == [getattr(MapConfig(), n) for n in fields]  # images, out, ..., progress
    build.map_images("IMAGES", "OUT", max_features=1024, poses_from="scene", progress=False)
    build.map_images("IMAGES", "OUT", config=MapConfig(max_features=1024, poses_from="scene"), progress=False)
    build.map_images("IMAGES", "OUT", config=MapConfig(max_features=99), max_features=1024, poses_from="scene",
                     progress=False)  # a keyword replaces the config's value
    assert calls[0] == calls[1] == calls[2] and calls[0][-1] is False
    with pytest.raises(TypeError):
        build.map_images("IMAGES", "OUT", max_feature=1024)


def test_the_command_hands_every_field_to_map_images(monkeypatch):
    seen = {}

    def fake(images, out, **kw):
        seen.update(kw)
        return type("R", (), {"registered": 1})()

    monkeypatch.setattr(map_cli, "map_images", fake)
    assert cli_main(["map", "IMAGES", "OUT", "--max-features", "1024", "--camera-model", "PINHOLE"]) == 0
    assert seen == {**dataclasses.asdict(MapConfig(max_features=1024, camera_model="PINHOLE")), "verbose": False}
