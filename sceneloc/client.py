"""A Python client for ``sceneloc serve`` (over httpx): send images, get poses.

    from sceneloc.client import Client
    with Client("http://127.0.0.1:8000", token=None) as c:
        answer = c.localize("photo.jpg", scene="room", session="cam-1")
        answer["results"][0]["cam_from_world"]

Answers are the service's JSON (docs/formats/http_api.md): ``sceneloc localize --format json`` for one image plus
the scene. Errors the service answers come back as :class:`ServiceError` with its code and message. This module
needs httpx only (the ``serve`` extra), not torch.
"""
from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from pathlib import Path

import httpx

from sceneloc.errors import InputError

TOKEN_ENV = "SCENELOC_TOKEN"
REQUEST_ID_HEADER = "X-Request-ID"  # sceneloc.serve.app's: the client needs no FastAPI
_SUFFIX_TYPES = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png"}


class ServiceError(InputError):
    """An error answer of the service (``status``, ``code``, ``message``), or no answer at all (``status`` 0);
    ``request_id`` is the id the service's log names the request by (its X-Request-ID), None without an answer."""

    def __init__(self, status: int, code: str, message: str, retry_after_s: float | None = None,
                 request_id: str | None = None):
        rid = f", request id {request_id}" if request_id else ""
        super().__init__(f"{message} (HTTP {status}, {code}{rid})" if status else message)
        self.status, self.code, self.message, self.retry_after_s = status, code, message, retry_after_s
        self.request_id = request_id


class Client:
    """A connection to a service at ``url``; ``token`` (default: the SCENELOC_TOKEN environment variable) is sent
    as a bearer token. ``retries``: how often a 503 (queue full) is retried after its Retry-After."""

    def __init__(self, url: str, token: str | None = None, timeout_s: float = 60.0, retries: int = 2):
        token = token if token is not None else os.environ.get(TOKEN_ENV) or None
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.url, self.retries = url.rstrip("/"), retries
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout_s)
        self._scene: str | None = None

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def health(self) -> dict:
        return self._call("GET", "/healthz")

    def scenes(self) -> list[dict]:
        return self._call("GET", "/v1/scenes")["scenes"]

    def localize(self, image: str | Path | bytes, scene: str | None = None, session: str | None = None,
                 intrinsics: Sequence[float] | None = None, focal: float | None = None, fov_deg: float | None = None,
                 name: str | None = None, media_type: str | None = None,
                 scene_size: tuple[int, int] | None = None) -> dict:
        """Localize one image: a file path, or JPEG/PNG bytes. ``scene``: needed where the service has several.
        ``intrinsics``: (fx, fy, cx, cy) in pixels of the image; or ``focal`` (pixels) or ``fov_deg`` (horizontal),
        principal point at the centre; none: the service's defaults (EXIF, the model's camera). ``session``: the
        same id for consecutive frames of one camera, so that the service tracks it. ``scene_size`` (width,
        height): ``intrinsics`` are then the calibration of the image's scene at that size (a 7-Scenes scene's), which
        the service uses as ``sceneloc localize`` uses a scene's: after the map's camera, scaled to the image."""
        if isinstance(image, (str, Path)):
            path = Path(image)
            try:
                data = path.read_bytes()
            except OSError as e:
                raise InputError(f"{path}: cannot read ({e.strerror})") from None
            media_type = media_type or _SUFFIX_TYPES.get(path.suffix.lower())
            name = name or path.name
        else:
            data = bytes(image)
        params: dict = {}
        if intrinsics is not None:
            if len(intrinsics) != 4:
                raise InputError(f"intrinsics {tuple(intrinsics)}: expected fx, fy, cx, cy")
            params.update(zip(("fx", "fy", "cx", "cy"), map(float, intrinsics)))
        if scene_size is not None:
            if intrinsics is None:
                raise InputError("scene_size: goes with the scene's intrinsics (fx, fy, cx, cy)")
            params.update(scene_width=int(scene_size[0]), scene_height=int(scene_size[1]))
        if focal is not None:
            params["focal"] = float(focal)
        if fov_deg is not None:
            params["fov"] = float(fov_deg)
        if session is not None:
            params["session"] = session
        if name is not None:
            params["name"] = name
        scene = scene or self._only_scene()
        return self._call("POST", f"/v1/scenes/{scene}/localize", params=params, content=data,
                          headers={"Content-Type": media_type or "application/octet-stream"})

    def close_session(self, session: str, scene: str | None = None) -> None:
        self._call("DELETE", f"/v1/scenes/{scene or self._only_scene()}/sessions/{session}")

    def _only_scene(self) -> str:
        if self._scene is None:
            names = [s["name"] for s in self.scenes()]
            if len(names) != 1:
                raise InputError(f"{self.url} serves {len(names)} scenes ({', '.join(names)}): name one")
            self._scene = names[0]
        return self._scene

    def _call(self, method: str, path: str, **kw) -> dict:
        for attempt in range(self.retries + 1):
            try:
                r = self._http.request(method, path, **kw)
            except httpx.HTTPError as e:
                raise ServiceError(0, "unreachable", f"{self.url}: {type(e).__name__}: {e}") from None
            if r.status_code == 503 and attempt < self.retries:
                time.sleep(_retry_after(r))
                continue
            break
        if r.status_code == 204:
            return {}
        try:
            body = r.json()
        except ValueError:
            body = {}
        if r.status_code >= 400:
            raise ServiceError(r.status_code, body.get("error", "http_error"),
                               body.get("message", r.text[:200] or r.reason_phrase),
                               _retry_after(r) if r.status_code == 503 else None,
                               body.get("request_id") or r.headers.get(REQUEST_ID_HEADER))
        return body


def _retry_after(r: httpx.Response) -> float:
    try:
        v = float(r.headers.get("retry-after", "1"))
    except ValueError:
        v = 1.0
    return min(60.0, v) if math.isfinite(v) and v > 0 else 1.0
