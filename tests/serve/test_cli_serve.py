"""``sceneloc serve`` as a command: it starts and answers (a subprocess), and refuses bad models and flags in one line."""
import os
import pickle
import shutil
import signal
import socket
import subprocess
import sys
import time

import httpx
import pytest

from sceneloc.cli.main import main as cli_main


def _serve(*args, env=None, **kw):
    return subprocess.Popen([sys.executable, "-m", "sceneloc", "serve", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, **kw)


def _one_error_line(capsys, *args) -> str:
    """The command in this process (faster than a subprocess: every case fails before the server starts)."""
    assert cli_main(["serve", *map(str, args)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("sceneloc: error:")]
    assert len(lines) == 1, err
    return lines[0]


class _CreatesMarker:
    """Unpickling this would create a file (the stand-in for running arbitrary code)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_bad_models_and_flags_are_one_line(tmp_path, small_model, capsys):
    assert "no such model file or folder" in _one_error_line(capsys, tmp_path / "missing.pt")
    (tmp_path / "empty").mkdir()
    assert "holds no model files" in _one_error_line(capsys, tmp_path / "empty")
    # a file whose unpickling would run code is data, never code: skipped as no model (a warning line names it),
    # and a folder of nothing else has no scene to serve
    folder = tmp_path / "models"
    folder.mkdir()
    marker = tmp_path / "pwned"
    (folder / "evil.pt").write_bytes(pickle.dumps({"format": "sceneloc-model", "version": 1,
                                                  "meta": _CreatesMarker(marker)}))
    assert cli_main(["serve", str(folder)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and not marker.exists()
    warnings = [ln for ln in err.splitlines() if ln.startswith("sceneloc: warning:")]
    errors = [ln for ln in err.splitlines() if ln.startswith("sceneloc: error:")]
    assert len(warnings) == 1 and "evil.pt" in warnings[0] and "not a sceneloc model" in warnings[0], err
    assert len(errors) == 1 and "holds no model files" in errors[0], err
    assert "--max-queue 0: must be positive" in _one_error_line(capsys, small_model, "--max-queue", "0")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        line = _one_error_line(capsys, small_model, "--port", taken.getsockname()[1])
        assert "cannot listen there" in line
    shutil.copy(small_model, tmp_path / "bad name!.pt")
    assert "cannot name a scene" in _one_error_line(capsys, tmp_path / "bad name!.pt")


def test_the_command_serves_until_interrupted(small_model, tiny_scene):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "SCENELOC_TOKEN": "from-the-environment"}
    proc = _serve(small_model, "--port", port, "--workers", "1", env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "no answer from sceneloc serve"
            try:
                if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.3)
        frame = next((tiny_scene / "seq-01").glob("*.color.png")).read_bytes()
        r = httpx.post(f"{url}/v1/scenes/small/localize", content=frame, headers={"Content-Type": "image/png"})
        assert r.status_code == 401  # the token came from SCENELOC_TOKEN
        r = httpx.post(f"{url}/v1/scenes/small/localize", content=frame, timeout=60,
                       headers={"Content-Type": "image/png", "Authorization": "Bearer from-the-environment"})
        assert r.status_code == 200 and r.json()["results"][0]["status"] == "ok"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            pytest.fail("sceneloc serve did not stop on SIGINT")
    assert proc.returncode in (0, 130), err
    assert "1 worker(s) x" in err and "bearer token required" in err and "Traceback" not in err
