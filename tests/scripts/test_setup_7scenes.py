"""scripts/setup_7scenes.py against a local HTTP server serving a tiny archive in the 7-Scenes layout."""
from __future__ import annotations

import http.server
import importlib.util
import io
import threading
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from sceneloc.scenes.sevenscenes import load_scene

TOOL = Path(__file__).resolve().parents[2] / "scripts" / "setup_7scenes.py"
spec = importlib.util.spec_from_file_location("setup_7scenes", TOOL)
setup_7scenes = importlib.util.module_from_spec(spec)
spec.loader.exec_module(setup_7scenes)


def _png(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", rgb)[1].tobytes()


def make_archive(scene: str = "tiny", seqs: int = 3, frames: int = 2) -> tuple[bytes, dict]:
    """``<scene>.zip`` as Microsoft packs it: ``<scene>/seq-XX.zip`` inner archives plus the split files."""
    rng = np.random.default_rng(0)
    poses = {}
    outer_buf = io.BytesIO()
    with zipfile.ZipFile(outer_buf, "w", zipfile.ZIP_DEFLATED) as outer:
        for s in range(1, seqs + 1):
            inner_buf = io.BytesIO()
            with zipfile.ZipFile(inner_buf, "w", zipfile.ZIP_DEFLATED) as inner:
                for i in range(frames):
                    stem = f"seq-{s:02d}/frame-{i:06d}"
                    world_from_cam = np.eye(4)
                    world_from_cam[:3, 3] = rng.normal(size=3)
                    poses[stem] = world_from_cam
                    inner.writestr(f"{stem}.color.png", _png(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)))
                    inner.writestr(f"{stem}.depth.png", _png(np.full((24, 32), 1500, np.uint16)))
                    inner.writestr(f"{stem}.pose.txt", "\n".join(" ".join(f"{v:.6e}" for v in row)
                                                                 for row in world_from_cam) + "\n")
            outer.writestr(f"{scene}/seq-{s:02d}.zip", inner_buf.getvalue())
        outer.writestr(f"{scene}/TrainSplit.txt", "sequence1\nsequence2\n")
        outer.writestr(f"{scene}/TestSplit.txt", "sequence3\n")
    return outer_buf.getvalue(), poses


class Server:
    """http.server in a thread serving ``files`` (name -> bytes), with or without Range support.

    ``drop_first_after``: the first GET sends only that many bytes of the body and closes the connection
    (a dropped transfer). ``requests`` records (path, Range header) of every GET.
    """

    def __init__(self, files: dict[str, bytes], ranges: bool, drop_first_after: int | None = None):
        self.files, self.ranges, self.drop = files, ranges, drop_first_after
        self.requests: list[tuple[str, str | None]] = []
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # keep test output clean
                pass

            def do_GET(self):
                rng = self.headers.get("Range")
                server.requests.append((self.path, rng))
                data = server.files.get(self.path.lstrip("/"))
                if data is None:
                    self.send_error(404)
                    return
                start, status = 0, 200
                if rng and server.ranges:
                    start = int(rng.removeprefix("bytes=").split("-")[0])
                    if start >= len(data):
                        self.send_response(416)
                        self.send_header("Content-Range", f"bytes */{len(data)}")
                        self.send_header("Content-Length", "0")
                        self.end_headers()
                        return
                    status = 206
                body = data[start:]
                self.send_response(status)
                self.send_header("Content-Length", str(len(body)))
                if status == 206:
                    self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
                self.end_headers()
                if server.drop is not None:
                    cut, server.drop = server.drop, None
                    self.wfile.write(body[:cut])
                    self.wfile.flush()
                    self.close_connection = True
                    return
                self.wfile.write(body)

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def _run(dest: Path, url: str, *extra: str) -> int:
    return setup_7scenes.main([str(dest), "--scenes", "tiny", "--base-url", url, "--retry-wait", "0.05",
                               "--timeout", "5", "--quiet", *extra])


def _check_scene(root: Path, poses: dict) -> None:
    scene = load_scene(root)
    assert [f.name for f in scene.train] == [f"seq-0{s}/frame-00000{i}" for s in (1, 2) for i in (0, 1)]
    assert [f.name for f in scene.test] == ["seq-03/frame-000000", "seq-03/frame-000001"]
    for f in scene.train + scene.test:
        np.testing.assert_allclose(f.world_from_cam, poses[f.name], atol=1e-5)
    assert not list(root.glob("*.zip")), "inner archives are removed after unpacking"


def test_resumes_a_dropped_transfer_with_range(tmp_path):
    data, poses = make_archive()
    with Server({"tiny.zip": data}, ranges=True, drop_first_after=len(data) // 3) as srv:
        assert _run(tmp_path / "7s", srv.url) == 0
    assert srv.requests[0] == ("/tiny.zip", None)
    assert srv.requests[1] == ("/tiny.zip", f"bytes={len(data) // 3}-"), "the retry resumes where it stopped"
    _check_scene(tmp_path / "7s" / "tiny", poses)
    assert not (tmp_path / "7s" / ".downloads" / "tiny.zip").exists(), "archive removed without --keep-zips"


def test_server_without_range_restarts_the_file(tmp_path):
    data, poses = make_archive()
    part = tmp_path / "7s" / ".downloads" / "tiny.zip.part"
    part.parent.mkdir(parents=True)
    part.write_bytes(data[:100])  # an earlier, interrupted run
    with Server({"tiny.zip": data}, ranges=False) as srv:
        assert _run(tmp_path / "7s", srv.url, "--keep-zips") == 0
    assert srv.requests == [("/tiny.zip", "bytes=100-")]  # asked to resume, got the whole file (200)
    assert (tmp_path / "7s" / ".downloads" / "tiny.zip").read_bytes() == data
    _check_scene(tmp_path / "7s" / "tiny", poses)


def test_complete_part_file_and_416(tmp_path):
    data, poses = make_archive()
    part = tmp_path / "7s" / ".downloads" / "tiny.zip.part"
    part.parent.mkdir(parents=True)
    part.write_bytes(data)  # downloaded completely, but interrupted before the rename
    with Server({"tiny.zip": data}, ranges=True) as srv:
        assert _run(tmp_path / "7s", srv.url) == 0
    _check_scene(tmp_path / "7s" / "tiny", poses)


def test_second_run_is_a_no_op(tmp_path):
    data, _ = make_archive()
    with Server({"tiny.zip": data}, ranges=True) as srv:
        assert _run(tmp_path / "7s", srv.url) == 0
        n = len(srv.requests)
        assert _run(tmp_path / "7s", srv.url) == 0
    assert len(srv.requests) == n


def test_corrupt_archive_fails_cleanly(tmp_path, capsys):
    data, _ = make_archive()
    # flip bytes inside the first stored member's data: the CRC check must catch it
    bad = bytearray(data)
    i = data.index(b"seq-01.zip") + 200
    bad[i:i + 8] = bytes(255 - b for b in bad[i:i + 8])
    with Server({"tiny.zip": bytes(bad)}, ranges=True) as srv:
        rc = _run(tmp_path / "7s", srv.url)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "corrupt" in err[0], err
    assert not (tmp_path / "7s" / "tiny").exists(), "nothing half-unpacked"
    assert not list((tmp_path / "7s").glob(".tiny.unpack-*"))


def test_checksum_file(tmp_path, capsys):
    import hashlib

    data, poses = make_archive()
    good = tmp_path / "good.sha256"
    good.write_text(f"{hashlib.sha256(data).hexdigest()}  tiny.zip\n")
    wrong = tmp_path / "wrong.md5"
    wrong.write_text(f"{'0' * 32}  tiny.zip\n")
    with Server({"tiny.zip": data}, ranges=True) as srv:
        assert _run(tmp_path / "a", srv.url, "--checksums", str(wrong)) == 2
        assert "md5" in capsys.readouterr().err
        assert not (tmp_path / "a" / "tiny").exists()
        assert _run(tmp_path / "b", srv.url, "--checksums", str(good)) == 0
    _check_scene(tmp_path / "b" / "tiny", poses)


def test_missing_scene_is_one_line_exit_2(tmp_path, capsys):
    with Server({}, ranges=True) as srv:
        assert _run(tmp_path / "7s", srv.url) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "404" in err[0]


def test_unreachable_server_is_exit_1(tmp_path, capsys):
    with Server({}, ranges=True) as srv:
        url = srv.url
    # the server is closed now: connections are refused
    rc = setup_7scenes.main([str(tmp_path / "7s"), "--scenes", "tiny", "--base-url", url, "--retries", "1",
                             "--retry-wait", "0.01", "--quiet"])
    assert rc == 1 and "run again to resume" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["../x", "a b"])
def test_bad_scene_name(tmp_path, name):
    assert setup_7scenes.main([str(tmp_path), "--scenes", name, "--quiet"]) == 2
