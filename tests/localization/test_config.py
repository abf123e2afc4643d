"""LocalizerConfig is the localizer's options' one home: every field is a ``sceneloc localize`` flag with the field's
default and choices, a Localizer built from a config is the one the same keywords build, and the other commands'
copies of these options (serve, benchmark) take their defaults and choices from it."""
import dataclasses

import cv2
import numpy as np
import pytest
import torch

import sceneloc
from sceneloc.cli import benchmark, localize, serve
from sceneloc.cli.common import Parser, config_values
from sceneloc.cli.main import main as cli_main
from sceneloc.localization import pnp
from sceneloc.localization.config import DEFAULT_MIN_INLIER_RATIO, DEFAULT_THRESHOLD_PX, LocalizerConfig
from sceneloc.localization.localizer import Localizer
from sceneloc.network.model import SceneCoordNet
from sceneloc.network.model_file import load_model, model_in_memory, save_model
from sceneloc.serve.config import ServeConfig

# the flags `sceneloc localize` had before its options moved into LocalizerConfig: their names stay
LOCALIZER_FLAGS = {"threshold_px": "--threshold", "iterations": "--iterations", "min_inlier_ratio": "--min-inlier-ratio",
                   "precision": "--precision", "refine": "--refine", "lens": "--camera"}


def _subparser(module, name: str):
    sub = Parser(prog="sceneloc").add_subparsers(dest="command")
    module.add_parser(sub)
    return sub.choices[name]


def _actions(parser) -> dict:
    return {a.dest: a for a in parser._actions}


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    """An untrained network with no keyframes and no int8 record (instant; only the localizer's state is checked)."""
    torch.manual_seed(0)
    arch = {"encoder_width": 8, "channels": 16, "head_hidden": 16}
    net = SceneCoordNet(center=(0.0, 0.0, 1.0), scale=2.0, **arch).eval()
    K = [[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]]
    path = tmp_path_factory.mktemp("config_model") / "m.pt"
    save_model(path, net, {"arch": arch, "train_size": [160, 120], "K": K})
    return path


def test_the_defaults_are_the_constants_they_were():
    c = LocalizerConfig()
    assert (c.threshold_px, c.iterations, c.min_inliers, c.min_inlier_ratio) == (
        DEFAULT_THRESHOLD_PX, pnp.DEFAULT_ITERATIONS, pnp.DEFAULT_MIN_INLIERS, DEFAULT_MIN_INLIER_RATIO)
    assert (c.precision, c.refine, c.lens, c.trust) == ("auto", "auto", "auto", True)
    assert sceneloc.LocalizerConfig is LocalizerConfig


def test_every_field_is_a_localize_flag_with_its_default():
    p = _subparser(localize, "localize")
    args = p.parse_args(["MODEL", "IMAGE"])
    actions = _actions(p)
    for f in dataclasses.fields(LocalizerConfig):
        assert f.name in actions, f"LocalizerConfig.{f.name} is no `sceneloc localize` flag"
        assert getattr(args, f.name) == f.default, f.name
        assert actions[f.name].help == f.metadata["help"], f.name
        if f.metadata.get("choices"):
            assert list(actions[f.name].choices) == list(f.metadata["choices"]), f.name
    assert LocalizerConfig(**config_values(args, LocalizerConfig)) == LocalizerConfig()
    for name, flag in LOCALIZER_FLAGS.items():
        assert flag in actions[name].option_strings, (name, flag)


def test_flags_fill_the_config():
    args = _subparser(localize, "localize").parse_args(
        ["MODEL", "IMAGE", "--threshold", "15", "--iterations", "500", "--min-inliers", "30", "--min-inlier-ratio",
         "0.1", "--precision", "fp32", "--refine", "none", "--camera", "none", "--no-trust"])
    assert LocalizerConfig(**config_values(args, LocalizerConfig)) == LocalizerConfig(
        threshold_px=15.0, iterations=500, min_inliers=30, min_inlier_ratio=0.1, precision="fp32", refine="none",
        lens="none", trust=False)


STATE = ("threshold_px", "iterations", "min_inliers", "min_inlier_ratio", "precision", "refine", "lens", "trust",
         "device", "model_path", "camera", "config")


def _state(loc: Localizer) -> dict:
    return {k: getattr(loc, k) for k in STATE}


def test_a_config_builds_the_localizer_the_keywords_build(model_file):
    options = dict(threshold_px=15.0, iterations=500, min_inliers=30, min_inlier_ratio=0.1, precision="fp32",
                   refine="none", lens="none", trust=False)
    by_config = Localizer(model_file, device="cpu", config=LocalizerConfig(**options))
    by_keywords = Localizer(model_file, device="cpu", **options)
    assert _state(by_config) == _state(by_keywords)
    assert (by_config.threshold_px, by_config.iterations, by_config.min_inliers, by_config.trust) == (15.0, 500, 30,
                                                                                                       False)
    # the defaults, and the keyword API's old None for "the default"
    plain = _state(Localizer(model_file, device="cpu"))
    assert plain == _state(Localizer(model_file, device="cpu", config=LocalizerConfig()))
    old = Localizer(model_file, device="cpu", iterations=None, min_inliers=None)
    assert (old.iterations, old.min_inliers) == (pnp.DEFAULT_ITERATIONS, pnp.DEFAULT_MIN_INLIERS) == (
        plain["iterations"], plain["min_inliers"])
    # a keyword replaces the config's value
    mixed = Localizer(model_file, device="cpu", config=LocalizerConfig(**options), threshold_px=25.0)
    assert mixed.threshold_px == 25.0 and mixed.iterations == 500
    with pytest.raises(TypeError):
        Localizer(model_file, device="cpu", threshold=15.0)  # the flag's name is not the keyword


def test_from_model_takes_the_config_too(model_file):
    model = load_model(model_file)
    in_memory = model_in_memory(model.net, dict(model.meta))
    config = LocalizerConfig(threshold_px=12.0, refine="none", trust=False)
    a = Localizer.from_model(in_memory, device="cpu", config=config)
    b = Localizer.from_model(in_memory, "cpu", threshold_px=12.0, refine="none", trust=False)
    assert _state(a) == _state(b)
    assert a.threshold_px == 12.0 and not a.trust


def test_serve_and_benchmark_take_the_localizer_options_from_the_config():
    fields = {f.name: f for f in dataclasses.fields(LocalizerConfig)}
    serve_args = _actions(_subparser(serve, "serve"))
    bench_args = _actions(_subparser(benchmark, "benchmark"))
    for name in ("precision", "refine"):
        for actions in (serve_args, bench_args):
            assert actions[name].default == fields[name].default
            assert list(actions[name].choices) == list(fields[name].metadata["choices"])
    assert ServeConfig().threshold == LocalizerConfig().threshold_px == serve_args["threshold"].default


def test_server_refuses_every_localizer_flag(tmp_path, capsys):
    image = tmp_path / "a.png"
    cv2.imwrite(str(image), np.zeros((12, 16, 3), np.uint8))
    # refused before any connection: the URL is never reached
    argv = ["localize", "room", str(image), "--server", "http://127.0.0.1:9", "--min-inliers", "30", "--no-trust",
            "--threshold", "5"]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert "--threshold, --min-inliers, --no-trust cannot be set here" in err, err
