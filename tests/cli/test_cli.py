import subprocess
import sys


def run(*args):
    return subprocess.run([sys.executable, "-m", "sceneloc", *args], capture_output=True, text=True)


def test_help_lists_commands():
    r = run("--help")
    assert r.returncode == 0 and "synth" in r.stdout and "info" in r.stdout


def test_bad_input_is_one_line_exit_2(tmp_path):
    r = run("info", str(tmp_path / "missing"))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"sceneloc: error: {tmp_path / 'missing'}: no such file or folder"]
    assert "Traceback" not in r.stderr


def test_synth_refuses_non_empty_folder(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "keep.txt").write_text("precious")
    r = run("synth", str(tmp_path / "x"), "--frames", "1", "--width", "32", "--height", "24")
    assert r.returncode == 2 and "not empty" in r.stderr
    assert (tmp_path / "x" / "keep.txt").read_text() == "precious"


def test_synth_then_info(tmp_path):
    r = run("synth", str(tmp_path / "s"), "--frames", "2", "--width", "64", "--height", "48")
    assert r.returncode == 0, r.stderr
    r = run("info", str(tmp_path / "s"), "--json")
    assert r.returncode == 0 and '"train_frames": 4' in r.stdout
