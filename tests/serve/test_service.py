"""sceneloc serve end to end: the real uvicorn server on a free loopback port (in a thread), a tiny trained model,
HTTP through httpx. Poses are checked against the frames' ground truth and against the in-process localizer;
every bad input gets its 4xx JSON error, and the service still answers right after all of them (the last test)."""
import asyncio
import json
import logging
import socket
import struct
import threading
import time
import zlib
from contextlib import contextmanager
from types import SimpleNamespace

import cv2
import httpx
import numpy as np
import pytest
import torch

from sceneloc.cli.main import main as cli_main
from sceneloc.client import Client, ServiceError
from sceneloc.errors import InputError
from sceneloc.geometry import invert_rigid, make_rigid, matrix_from_quat_wxyz, pose_error
from sceneloc.localization.localizer import PRIOR_MAX_ROTATION_RAD, Localizer
from sceneloc.localization.tracking import Track
from sceneloc.localization.trust import MIN_NETWORK_AGREEMENT
from sceneloc.localization.uploads import decode_image
from sceneloc.scenes.sevenscenes import load_scene
from sceneloc.scenes.synthetic import make_room, make_trajectory, render
from sceneloc.serve.config import ServeConfig
from sceneloc.serve.server import build_service, listen_socket

TOKEN = "test-token-123"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
LIMITS = {"max_bytes": 400_000, "max_pixels": 1_000_000, "body_timeout": 1.5, "max_sessions": 50, "max_queue": 8,
          "session_timeout": 600.0}  # no session expires during the module, however slow the machine


@contextmanager
def running(model, **options):
    """The service over ``model`` on a free loopback port, uvicorn in a thread; yields (url, service)."""
    threads = torch.get_num_threads()
    config = ServeConfig(workers=1, threads=1, **options)
    service = build_service(model, config)
    sock = listen_socket("127.0.0.1", 0)  # as `sceneloc serve` binds (TCP_NODELAY on its connections)
    thread = threading.Thread(target=service.run, args=(sock,), daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not service.server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "server did not start"
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{sock.getsockname()[1]}", service
    finally:
        service.server.should_exit = True
        thread.join(15)
        sock.close()
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def svc(small_model, tiny_scene):
    with running(small_model, token=TOKEN, **LIMITS) as (url, service):
        scene = load_scene(tiny_scene)
        http = httpx.Client(base_url=url, headers=AUTH, timeout=30)
        yield SimpleNamespace(url=url, service=service, http=http, scene=scene, model=small_model,
                              loc=Localizer(small_model, device="cpu"))
        http.close()


@pytest.fixture(scope="module")
def video(tiny_scene) -> list[tuple[bytes, np.ndarray]]:
    """(PNG, cam_from_world) of 12 video-like frames: the start of tiny_scene's seq-01 lap rendered at 300 frames a
    lap instead of 30 (about 1 degree apart; the scene's own frames are 12 degrees apart, too far for a prior)."""
    room = make_room(3)  # tiny_scene's room (seed 3) and its first lap (seed 3 * 1000 + 1)
    K = load_scene(tiny_scene).K
    out = []
    for world_from_cam in make_trajectory(3001, 300, room)[:12]:
        rgb, _ = render(room, K, invert_rigid(world_from_cam), 160, 120)
        out.append((_png(rgb), invert_rigid(world_from_cam)))
    return out


def _png(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()


def _jpeg(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()


def _cam_from_world(record: dict) -> np.ndarray:
    c = record["cam_from_world"]
    return make_rigid(matrix_from_quat_wxyz(np.array(c["quat_wxyz"])), np.array(c["t"]))


def _post(svc, body: bytes, content_type="image/png", scene="small", headers=None, **params) -> httpx.Response:
    return svc.http.post(f"/v1/scenes/{scene}/localize", content=body, params=params,
                         headers={"Content-Type": content_type, **(headers or {})})


def _right_pose(svc, frame, record: dict) -> None:
    """A served pose: the in-process localizer's (same pixels, same intrinsics) and near the ground truth."""
    assert record["status"] == "ok", record["reason"]
    here = svc.loc.localize(svc.scene.load_color(frame), K=svc.scene.K)
    assert here.ok and np.allclose(_cam_from_world(record), here.cam_from_world, atol=1e-6)
    dt, dr = pose_error(_cam_from_world(record), frame.cam_from_world)
    # a coarse model: at this threshold 11 cm (median) and up to 32 cm / 12.4 deg off on its 60 training frames, 27 cm
    # on frame 21 that these tests send; the precise check against ground truth is the trained keyframe model's
    # (test_a_folder_serves_each_model_as_a_scene)
    assert dt < 0.3 and np.degrees(dr) < 12, (dt, np.degrees(dr))


# --- poses ------------------------------------------------------------------------------------------

def test_a_synthetic_frame_gets_its_pose(svc):
    f = svc.scene.train[7]
    r = _post(svc, f.color_path.read_bytes())
    assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["format"] == "sceneloc-localization" and doc["scene"] == "small" and doc["images"] == 1
    assert doc["model"] == "small.pt" and doc["session"] is None
    rec = doc["results"][0]
    assert rec["image"] == "upload" and rec["intrinsics"]["source"] == "model"
    _right_pose(svc, f, rec)
    assert not rec["prior_used"] and not rec["fallback"]


def test_multipart_jpeg_with_intrinsics_client_and_cli(svc, capsys):
    f = svc.scene.train[21]
    K = svc.scene.K
    fields = {"fx": str(K[0, 0]), "fy": str(K[1, 1]), "cx": str(K[0, 2]), "cy": str(K[1, 2])}
    r = svc.http.post("/v1/scenes/small/localize", files={"image": ("frame.png", f.color_path.read_bytes(),
                                                                    "image/png")}, data=fields)
    assert r.status_code == 200, r.text
    rec = r.json()["results"][0]
    assert rec["image"] == "frame.png" and rec["intrinsics"]["source"] == "given"
    _right_pose(svc, f, rec)
    # a JPEG through the client (one scene: it needs no name)
    with Client(svc.url, token=TOKEN) as c:
        assert [s["name"] for s in c.scenes()] == ["small"]
        info = c.scenes()[0]
        assert (info["width"], info["height"]) == (160, 120) and info["map_bytes"] == svc.model.stat().st_size
        doc = c.localize(_jpeg(svc.scene.load_color(f)), media_type="image/jpeg", intrinsics=K[[0, 1, 0, 1], [0, 1, 2, 2]])
        dt, _ = pose_error(_cam_from_world(doc["results"][0]), f.cam_from_world)
        assert doc["results"][0]["status"] == "ok" and dt < 0.2
    # and the CLI, whose JSON is the local one's
    assert cli_main(["localize", "small", str(f.color_path), "--server", svc.url, "--token", TOKEN,
                     "--format", "json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scene"] == "small" and out["server"] == svc.url and out["refine"] == "none"
    _right_pose(svc, f, out["results"][0])
    # --sequence: the frames go as one session, closed at the end
    sessions = svc.http.get("/healthz").json()["sessions"]
    frames = [str(g.color_path) for g in svc.scene.train[21:23]]
    assert cli_main(["localize", "small", *frames, "--server", svc.url, "--token", TOKEN, "--sequence",
                     "--format", "json"]) == 0
    second = json.loads(capsys.readouterr().out)["results"][1]
    assert second["prior_used"] or second["fallback"]  # the second frame was offered the first one's pose
    assert svc.http.get("/healthz").json()["sessions"] == sessions


def test_a_session_tracks_and_falls_back_where_the_prior_disagrees(svc, video):
    recs = []
    for png, _ in video:
        r = _post(svc, png, session="cam-1")
        assert r.status_code == 200, r.text
        recs.append(r.json())
    assert recs[0]["session_new"] and not any(d["session_new"] for d in recs[1:])
    first = recs[0]["results"][0]
    assert not first["prior_used"] and not first["fallback"]
    used = [d["results"][0]["prior_used"] for d in recs[1:]]
    # most frames from the prior: this coarse model's prior disagrees now and then, and two fallbacks in a row make
    # the session skip the prior for a frame or two (tracking.MAX_SKIP)
    assert sum(used) >= 0.5 * len(used), [(d["results"][0]["fallback"], d["results"][0]["reason"]) for d in recs]
    # the served session is sceneloc.localization.tracking's Track, frame by frame (this coarse model is 10 cm off
    # on its training frames and far worse between them, so the poses are checked against the same computation
    # here; tests/localization/test_tracking.py checks tracked poses against ground truth with keyframes)
    track = Track()
    for (png, _), d in zip(video, recs):
        here = track.localize(svc.loc, decode_image(png))
        rec = d["results"][0]
        assert (rec["status"], rec["prior_used"], rec["fallback"]) == (here.status, here.prior_used, here.fallback)
        if here.ok:
            assert np.allclose(_cam_from_world(rec), here.cam_from_world, atol=1e-6)
    dt, dr = pose_error(_cam_from_world(first), video[0][1])  # the first frame is the scene's first training frame
    assert dt < 0.2 and np.degrees(dr) < 10, (dt, np.degrees(dr))
    # a camera that "jumps" to a frame far from where its session expects it: the prior disagrees (a new session,
    # whose one frame so far leaves it trying the prior)
    start = video[0][1]
    far = max(svc.scene.train, key=lambda g: pose_error(g.cam_from_world, start)[1])  # looking the other way
    assert pose_error(far.cam_from_world, start)[1] > 3 * PRIOR_MAX_ROTATION_RAD
    assert _post(svc, video[0][0], session="cam-2").json()["results"][0]["status"] == "ok"
    d = _post(svc, far.color_path.read_bytes(), session="cam-2").json()["results"][0]
    assert d["fallback"] and not d["prior_used"]
    _right_pose(svc, far, d)  # full relocalization: the pose of a query without a session
    d = _post(svc, far.color_path.read_bytes(), session="cam-2").json()["results"][0]
    assert d["prior_used"] and not d["fallback"]  # tracking from the new place
    dt, _ = pose_error(_cam_from_world(d), far.cam_from_world)
    assert dt < 0.2
    assert svc.http.delete("/v1/scenes/small/sessions/cam-1").status_code == 204
    assert svc.http.delete("/v1/scenes/small/sessions/cam-1").json()["error"] == "unknown_session"


def test_a_session_whose_prior_drifts_gets_no_pose_from_it(trained_kf_model, kf_scene):
    """Issue 33's drift test through the service (tests/localization/test_tracking.py has it in process): the
    session's last poses are moved 30 cm / 10 deg off, as a drifting track's would be. No ok pose may come from
    that prior: each is within 2 cm / 1 deg of the truth (full relocalization's, or the keyframes' that found the
    camera despite the prior), where a pose from the drifted prior would be 30 cm / 10 deg off. (Check mode has
    no such test: the test model's network alone finds 21-27 inliers of 1200, so every pose is a stand-in.)"""
    room = make_room(1)  # kf_scene's room and the start of its first lap, rendered video-like (2 deg apart)
    K = load_scene(kf_scene).K
    frames = []
    for world_from_cam in make_trajectory(1001, 200, room)[:9]:
        rgb, _ = render(room, K, invert_rigid(world_from_cam), 320, 240)
        frames.append((_png(rgb), invert_rigid(world_from_cam)))
    with running(trained_kf_model) as (url, service), httpx.Client(base_url=url, timeout=60) as http:
        def post(png):
            r = http.post("/v1/scenes/room/localize", content=png, params={"session": "drift"},
                          headers={"Content-Type": "image/png"})
            assert r.status_code == 200, r.text
            return r.json()["results"][0]

        recs = [post(png) for png, _ in frames[:4]]
        assert all(d["status"] == "ok" for d in recs) and sum(d["prior_used"] for d in recs) >= 2, recs
        track, new = service.server.config.app.state.sessions.get("room", "drift")
        assert not new and len(track.history) == 2
        drifted = [make_rigid(_turn(10.0), np.array([0.3, -0.3, 0.3]) / np.sqrt(3)) @ T for T in track.history]
        track.history = drifted
        dt, dr = pose_error(track.predict(), frames[4][1])
        assert 0.25 < dt < 0.4 and 8 < np.degrees(dr) < 12, (dt, np.degrees(dr))
        for i, (png, truth) in enumerate(frames[4:]):
            d = post(png)
            if i == 0:
                assert d["prior_used"] or d["fallback"], d  # the service's localizer got the drifted prior
            if d["status"] == "ok":
                dt, dr = pose_error(_cam_from_world(d), truth)
                assert dt < 0.02 and np.degrees(dr) < 1.0, (i, d["prior_used"], dt, np.degrees(dr))
                assert d["network_agreement"] >= MIN_NETWORK_AGREEMENT, d  # the verdict ran on it


def _turn(deg: float, axis=(0.6, -0.8, 0.0)) -> np.ndarray:
    return cv2.Rodrigues(np.radians(deg) * np.asarray(axis, float))[0]


def test_a_folder_serves_each_model_as_a_scene(small_model, trained_kf_model, kf_scene, tmp_path):
    folder = tmp_path / "models"
    folder.mkdir()
    (folder / "room.pt").write_bytes(trained_kf_model.read_bytes())
    (folder / "tiny.pt").write_bytes(small_model.read_bytes())
    with running(folder) as (url, _):
        scenes = {s["name"]: s for s in httpx.get(f"{url}/v1/scenes").json()["scenes"]}
        assert set(scenes) == {"room", "tiny"}
        assert scenes["room"]["keyframes"] == 40 and scenes["room"]["refine"] == "keyframes"
        assert scenes["tiny"]["keyframes"] == 0 and scenes["tiny"]["refine"] == "none"
        assert (scenes["room"]["width"], scenes["room"]["height"]) == (320, 240)
        scene = load_scene(kf_scene)
        # training views, and test views this model confirms (seq-03 frame 18 is unconfirmed: 2 cells agree)
        for f in scene.train[1::9] + scene.test[:13:6]:
            r = httpx.post(f"{url}/v1/scenes/room/localize", content=f.color_path.read_bytes(),
                           headers={"Content-Type": "image/png"}, timeout=60)
            rec = r.json()["results"][0]
            # the trained network agrees with its keyframes, which lift the pose with depth: within 2 cm
            assert rec["status"] == "ok" and rec["refinement"] == "keyframes", rec["reason"]
            dt, dr = pose_error(_cam_from_world(rec), f.cam_from_world)
            assert dt < 0.02 and np.degrees(dr) < 1.0, (f.name, dt, np.degrees(dr))
        r = httpx.post(f"{url}/v1/scenes/small/localize", content=b"x", headers={"Content-Type": "image/png"})
        assert r.status_code == 404 and "room, tiny" in r.json()["message"]


def test_a_folder_serves_complete_models_only_and_names_the_others(small_model, tmp_path, capsys):
    folder = tmp_path / "models"
    folder.mkdir()
    data = small_model.read_bytes()
    (folder / "room.pt").write_bytes(data)
    (folder / "cut.pt").write_bytes(data[:len(data) // 2])  # truncated
    (folder / "room.pt.validate.pt").write_bytes(data)  # an interrupted older training's side file
    with running(folder) as (url, _):
        assert [s["name"] for s in httpx.get(f"{url}/v1/scenes").json()["scenes"]] == ["room"]
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("sceneloc: warning:")]
    assert len(err) == 2 and f"{folder / 'cut.pt'}: skipped: not a sceneloc model file" in err[0]
    assert f"{folder / 'room.pt.validate.pt'}: skipped: a validation copy" in err[1]
    (folder / "room.pt").unlink()
    with pytest.raises(InputError, match="no model files"):
        build_service(folder, ServeConfig(workers=1, threads=1))


# --- bad input --------------------------------------------------------------------------------------

def _bomb_png(w: int, h: int) -> bytes:
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    rows = zlib.compress((b"\x00" * (3 * w + 1)) * h, 9)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)) + \
        chunk(b"IDAT", rows) + chunk(b"IEND", b"")


def _bad_cases(svc):
    f = svc.scene.train[7]
    png = f.color_path.read_bytes()
    jpg = _jpeg(svc.scene.load_color(f))
    return [
        ("not an image", dict(body=b"GIF89a is not what this is" * 10), 400, "unsupported_format"),
        ("text", dict(body=b"hello" * 100), 400, "not_an_image"),
        ("truncated jpeg", dict(body=jpg[:len(jpg) * 2 // 3], content_type="image/jpeg"), 400, "truncated"),
        ("truncated png", dict(body=png[:len(png) // 2]), 400, "truncated"),
        ("empty", dict(body=b""), 400, "empty"),
        ("too many bytes", dict(body=png + b"\0" * LIMITS["max_bytes"]), 413, "too_large"),
        ("bomb", dict(body=_bomb_png(3000, 2000)), 413, "too_many_pixels"),
        ("unknown scene", dict(body=png, scene="nowhere"), 404, "unknown_scene"),
        ("negative focal", dict(body=png, fx=-500, fy=500, cx=80, cy=60), 422, "bad_parameter"),
        ("nan focal", dict(body=png, focal="nan"), 422, "bad_parameter"),
        ("partial intrinsics", dict(body=png, fx=130), 422, "bad_parameter"),
        ("principal point outside", dict(body=png, fx=130, fy=130, cx=320, cy=240), 400, "bad_intrinsics"),
        ("wrong content type", dict(body=png, content_type="text/plain"), 415, "unsupported_media_type"),
        ("png sent as jpeg", dict(body=png, content_type="image/jpeg"), 400, "not_an_image"),
        ("long session", dict(body=png, session="s" * 200), 422, "bad_parameter"),
        ("odd session", dict(body=png, session="../../etc passwd"), 422, "bad_parameter"),
        ("unknown parameter", dict(body=png, fov_deg=60), 422, "bad_parameter"),
        ("no token", dict(body=png, headers={"Authorization": ""}), 401, "unauthorized"),
        ("wrong token", dict(body=png, headers={"Authorization": "Bearer nope"}), 401, "unauthorized"),
    ]


def test_bad_input_gets_a_clear_4xx_json_error(svc):
    for what, case, status, code in _bad_cases(svc):
        r = _post(svc, **case)
        assert r.status_code == status, (what, r.status_code, r.text)
        doc = r.json()
        assert doc["error"] == code, (what, doc)
        assert doc["message"] and "\n" not in doc["message"] and "Traceback" not in doc["message"], what
    assert _post(svc, b"x", headers={"Authorization": ""}).headers["www-authenticate"] == "Bearer"
    assert svc.http.get("/v1/scenes", headers={"Authorization": ""}).status_code == 401
    assert httpx.get(f"{svc.url}/healthz").status_code == 200  # probes need no token
    assert svc.http.get("/v1/nothing").json()["error"] == "not_found"
    # a multipart form without its image, and one that gives a parameter twice
    r = svc.http.post("/v1/scenes/small/localize", files={"photo": ("a.png", b"x", "image/png")})
    assert r.status_code == 400 and r.json()["error"] == "bad_form"
    r = svc.http.post("/v1/scenes/small/localize?focal=100", files={"image": ("a.png", b"x", "image/png")},
                      data={"focal": "100"})
    assert r.status_code == 400 and "both" in r.json()["message"]


def test_a_client_that_trickles_its_body_times_out(svc):
    host, port = svc.url.removeprefix("http://").split(":")
    t0 = time.monotonic()
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(f"POST /v1/scenes/small/localize HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
                  f"Content-Type: image/png\r\nContent-Length: 100000\r\n\r\n".encode())
        answer = b""
        for _ in range(40):  # one byte every 0.1 s: it would take hours
            try:
                s.sendall(b"\x89")
            except OSError:
                break
            s.settimeout(0.1)
            try:
                answer += s.recv(4096)
                if b'"}' in answer:  # the end of the JSON error
                    break
            except TimeoutError:
                pass
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    assert b'"error":"timeout"' in answer and time.monotonic() - t0 < 3 * LIMITS["body_timeout"]


def test_a_full_queue_answers_503_with_retry_after(svc):
    f = svc.scene.train[7]
    body = f.color_path.read_bytes()

    async def burst():
        async with httpx.AsyncClient(base_url=svc.url, headers={**AUTH, "Content-Type": "image/png"}, timeout=60,
                                     limits=httpx.Limits(max_connections=60)) as c:
            return await asyncio.gather(*(c.post("/v1/scenes/small/localize", content=body) for _ in range(60)))

    answers = asyncio.run(burst())
    codes = [a.status_code for a in answers]
    assert set(codes) <= {200, 503} and codes.count(503) > 0 and codes.count(200) >= 1 + LIMITS["max_queue"] // 2
    for a in answers:
        if a.status_code == 503:
            assert a.json()["error"] == "queue_full" and int(a.headers["retry-after"]) >= 1
        else:
            _right_pose(svc, f, a.json()["results"][0])


def test_a_thousand_sessions_at_once_keep_memory_bounded(svc):
    small = _png(cv2.resize(svc.scene.load_color(svc.scene.train[7]), (16, 12), interpolation=cv2.INTER_AREA))
    focal = float(svc.scene.K[0, 0])  # the model's focal length: the network sees 16x12 pixels, a quick query

    async def open_all():
        async with httpx.AsyncClient(base_url=svc.url, headers={**AUTH, "Content-Type": "image/png"}, timeout=60,
                                     limits=httpx.Limits(max_connections=8)) as c:  # within the queue: no 503
            return await asyncio.gather(*(c.post("/v1/scenes/small/localize", content=small,
                                                 params={"session": f"s{i}", "focal": focal}) for i in range(1000)))

    answers = asyncio.run(open_all())
    assert [a.status_code for a in answers] == [200] * 1000
    assert all(a.json()["session_new"] for a in answers)
    health = svc.http.get("/healthz").json()
    assert health["sessions"] == LIMITS["max_sessions"]  # the oldest were dropped
    assert svc.service.server.config.app.state.sessions.dropped >= 1000 - LIMITS["max_sessions"]


def test_openapi_describes_the_api(svc):
    spec = svc.http.get("/openapi.json").json()
    post = spec["paths"]["/v1/scenes/{scene}/localize"]["post"]
    assert {"image/jpeg", "image/png", "multipart/form-data"} <= set(post["requestBody"]["content"])
    assert {p["name"] for p in post["parameters"]} >= {"scene", "fx", "fy", "cx", "cy", "focal", "fov", "session"}
    ok = post["responses"]["200"]["content"]["application/json"]["schema"]["$ref"].rsplit("/", 1)[1]
    assert ok == "LocalizeResponse" and "ResultRecord" in spec["components"]["schemas"]
    assert {"401", "404", "413", "415", "422", "503"} <= set(post["responses"])


def _metrics(svc) -> dict[str, float]:
    values = {}
    for line in svc.http.get("/metrics").text.splitlines():
        if not line.startswith("#"):
            key, v = line.rsplit(" ", 1)
            values[key] = float(v)
    return values


def _burst(svc, body: bytes, n: int) -> list[httpx.Response]:
    async def burst():
        async with httpx.AsyncClient(base_url=svc.url, headers={**AUTH, "Content-Type": "image/png"}, timeout=60,
                                     limits=httpx.Limits(max_connections=n)) as c:
            return await asyncio.gather(*(c.post("/v1/scenes/small/localize", content=body) for _ in range(n)))

    return asyncio.run(burst())


def test_metrics_count_what_happened(svc, video):
    """Each counter grows by what this test itself did (the earlier tests' queries are in the counters too)."""
    before = _metrics(svc)
    seen = {"ok": 0, "used": 0, "fallback": 0}
    for png, _ in video[:6]:  # a session that tracks
        rec = _post(svc, png, session="metrics-1").json()["results"][0]
        seen["ok"] += rec["status"] == "ok"
        seen["used"] += rec["prior_used"]
        seen["fallback"] += rec["fallback"]
    far = max(svc.scene.train, key=lambda g: pose_error(g.cam_from_world, video[0][1])[1])  # the other way
    rec = _post(svc, far.color_path.read_bytes(), session="metrics-1").json()["results"][0]
    assert rec["fallback"] and rec["status"] == "ok"
    seen["ok"] += 1
    seen["fallback"] += 1
    assert seen["used"] >= 3  # a session whose prior stood
    assert _post(svc, video[0][0], content_type="text/plain").status_code == 415
    tiny = _png(cv2.resize(svc.scene.load_color(svc.scene.train[7]), (16, 12), interpolation=cv2.INTER_AREA))
    for _ in range(3):  # 16x12 pixels: no pose
        assert _post(svc, tiny, focal=float(svc.scene.K[0, 0])).json()["results"][0]["status"] == "failed"
    codes = [a.status_code for a in _burst(svc, svc.scene.train[7].color_path.read_bytes(), 60)]
    assert codes.count(503) > 0
    seen["ok"] += codes.count(200)
    after = _metrics(svc)

    def grew(key):
        return after.get(key, 0.0) - before.get(key, 0.0)

    assert grew('sceneloc_queries_total{scene="small",status="ok"}') == seen["ok"]
    assert grew('sceneloc_rejected_total{status="415",error="unsupported_media_type"}') == 1
    assert grew('sceneloc_rejected_total{status="503",error="queue_full"}') == codes.count(503)
    assert grew('sceneloc_session_queries_total{scene="small",prior="used"}') == seen["used"]
    assert grew('sceneloc_session_queries_total{scene="small",prior="fallback"}') == seen["fallback"]
    assert sum(grew(k) for k in after if k.startswith("sceneloc_failures_total")) == 3
    assert grew('sceneloc_query_seconds_count{scene="small"}') == seen["ok"] + 3
    assert after['sceneloc_query_seconds_count{scene="small"}'] == after['sceneloc_query_seconds_bucket{scene="small",le="+Inf"}']
    assert after["process_resident_memory_bytes"] > 0


def test_still_right_after_bad_input_and_a_full_queue(svc):
    for _, case, status, _ in _bad_cases(svc):
        assert _post(svc, **case).status_code == status
    codes = [a.status_code for a in _burst(svc, svc.scene.train[7].color_path.read_bytes(), 60)]
    assert codes.count(503) > 0
    assert svc.http.get("/healthz").json()["queue_waiting"] == 0
    for f in svc.scene.train[5:60:18]:
        r = _post(svc, f.color_path.read_bytes())
        assert r.status_code == 200
        _right_pose(svc, f, r.json()["results"][0])
    assert svc.http.get("/healthz").json()["queue_waiting"] == 0


def test_service_errors_reach_the_client_and_the_cli(svc, tmp_path, capsys):
    with Client(svc.url) as c:  # no token
        with pytest.raises(ServiceError) as e:
            c.scenes()
        assert e.value.status == 401 and e.value.code == "unauthorized"
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    assert cli_main(["localize", "small", str(bad), "--server", svc.url, "--token", TOKEN]) == 2
    assert "bad.png" in capsys.readouterr().err
    assert cli_main(["localize", "small", str(bad), "--server", svc.url, "--threshold", "5"]) == 2
    assert "--threshold cannot be set" in capsys.readouterr().err
    with Client("http://127.0.0.1:9", timeout_s=2) as c:  # nothing listens there
        with pytest.raises(ServiceError) as e:
            c.health()
        assert e.value.code == "unreachable"


def test_an_internal_error_is_logged_with_its_request_id_and_not_echoed(small_model, tiny_scene, caplog,
                                                                        monkeypatch):
    secret = "/srv/private/scene-data: disk quota"
    with running(small_model) as (url, service):
        def broken(*args, **kwargs):
            raise RuntimeError(secret)

        png = load_scene(tiny_scene).train[7].color_path.read_bytes()
        ok = httpx.post(f"{url}/v1/scenes/small/localize", content=png, headers={"Content-Type": "image/png"})
        assert ok.status_code == 200 and len(ok.headers["X-Request-ID"]) == 32  # every answer has its id
        bad = httpx.post(f"{url}/v1/scenes/small/localize", content=b"", headers={"Content-Type": "image/png"})
        assert bad.status_code == 400 and bad.json()["error"] == "empty" and bad.json()["message"]  # 4xx say why
        assert bad.json()["request_id"] == bad.headers["X-Request-ID"] != ok.headers["X-Request-ID"]
        monkeypatch.setattr(service.scenes["small"].localizer, "localize", broken)
        caplog.set_level(logging.ERROR, logger="sceneloc.serve")
        r = httpx.post(f"{url}/v1/scenes/small/localize", content=png, headers={"Content-Type": "image/png"})
        rid = r.headers["X-Request-ID"]
        assert r.status_code == 500 and r.json() == {"error": "internal", "request_id": rid,
                                                     "message": f"internal error (request id {rid}: the service's "
                                                                "log has the details)"}
        assert secret not in r.text and "RuntimeError" not in r.text
        logged = [rec for rec in caplog.records if rec.name == "sceneloc.serve" and rid in rec.getMessage()]
        assert len(logged) == 1 and logged[0].exc_info is not None
        assert secret in caplog.text and "Traceback" in caplog.text and "in broken" in caplog.text
        with Client(url) as c:
            with pytest.raises(ServiceError) as e:
                c.localize(png, scene="small", media_type="image/png")
        assert e.value.status == 500 and e.value.code == "internal" and len(e.value.request_id) == 32
        assert e.value.request_id in str(e.value) and secret not in str(e.value)
        assert f"request {e.value.request_id} " in caplog.text  # the client's id finds the traceback


def test_a_scene_frame_gets_the_same_pose_through_the_service_as_here(svc, tiny_scene, tmp_path, capsys):
    """``--server`` sends a 7-Scenes frame's calibration as the local path finds it (scene_K), so the service
    solves it with the same intrinsics: the same pose. The copy's calibration is not the model's, or the model's
    own camera would give the same pose by chance."""
    import shutil

    scene_dir = tmp_path / "room"
    shutil.copytree(tiny_scene, scene_dir)
    K = svc.scene.K.copy()
    K[0, 0] *= 1.06
    K[1, 1] *= 1.06
    K[0, 2] += 1.5
    np.savetxt(scene_dir / "intrinsics.txt", K)
    frames = [str(scene_dir / f.color_path.relative_to(tiny_scene)) for f in svc.scene.test[::10]]
    assert cli_main(["localize", str(svc.model), *frames, "--format", "json", "--device", "cpu"]) == 0
    here = json.loads(capsys.readouterr().out)["results"]
    assert cli_main(["localize", "small", *frames, "--server", svc.url, "--token", TOKEN, "--format", "json"]) == 0
    there = json.loads(capsys.readouterr().out)["results"]
    assert any(r["status"] == "ok" for r in here)
    for a, b in zip(here, there, strict=True):
        assert a["intrinsics"] == b["intrinsics"] and a["intrinsics"]["source"] == "scene"
        assert np.isclose(a["intrinsics"]["fx"], K[0, 0])
        assert (a["status"], a["inliers"]) == (b["status"], b["inliers"])
        if a["status"] == "ok":
            assert np.abs(_cam_from_world(a) - _cam_from_world(b)).max() < 1e-6
