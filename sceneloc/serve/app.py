"""The FastAPI application: routes, the query's path from request bytes to a pose, and every error as JSON.

A query's bytes are read on the event loop (with a size limit and a deadline); everything that costs CPU
(decoding, the network, RANSAC, keyframes) runs in a worker thread (:mod:`sceneloc.serve.dispatch`), so the loop
keeps answering while the models work. HTTP API: docs/formats/http_api.md.
"""
from __future__ import annotations

import asyncio
import hmac
import logging
import time
import uuid
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import ValidationError
from starlette.datastructures import MutableHeaders, UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.formparsers import MultiPartException, MultiPartParser

from sceneloc import __version__
from sceneloc.errors import InputError
from sceneloc.localization.localizer import LocalizationResult
from sceneloc.localization.output import to_json
from sceneloc.localization.queries import check_intrinsics
from sceneloc.localization.uploads import MEDIA_TYPES, UploadError, decode_image
from sceneloc.serve import metrics as metrics_mod
from sceneloc.serve.config import ServeConfig
from sceneloc.serve.dispatch import Dispatcher, QueueFull
from sceneloc.serve.scenes import Scene
from sceneloc.serve.schemas import (
    ErrorResponse,
    HealthResponse,
    LocalizeParams,
    LocalizeResponse,
    ScenesResponse,
)
from sceneloc.serve.sessions import SessionStore

RAW_TYPES = (*MEDIA_TYPES, "application/octet-stream")  # the image as the body; octet-stream: format from its bytes
MULTIPART = "multipart/form-data"
# what a multipart form may hold besides the image: LocalizeParams' fields, and no more (each at most 1 kB)
MAX_FORM_FIELDS = 16
UPLOAD_ERROR_STATUS = {"too_many_pixels": 413}  # the others are 400
REQUEST_ID_HEADER = "X-Request-ID"  # on every answer; the log names a failed request by it
logger = logging.getLogger("sceneloc.serve")


class ApiError(Exception):
    """An error answer: HTTP ``status``, a machine-readable ``code`` and one line of ``message``."""

    def __init__(self, status: int, code: str, message: str, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status, self.code, self.message, self.headers = status, code, message, headers


def _error_responses(*statuses: int) -> dict:
    return {s: {"model": ErrorResponse} for s in statuses}


@dataclass
class _Answer:
    doc: dict
    result: LocalizationResult
    session_new: bool
    seconds: float


def create_app(scenes: dict[str, Scene], config: ServeConfig, workers: int, threads_per_worker: int) -> FastAPI:
    """The service's app over loaded scenes; its worker threads start with the app and stop with it."""
    sessions = SessionStore(config.max_sessions, config.session_timeout)
    metrics = metrics_mod.Metrics()
    state: dict = {}

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        state["dispatcher"] = Dispatcher(workers, config.max_queue)
        try:
            yield
        finally:
            state.pop("dispatcher").close()

    app = FastAPI(title="sceneloc", version=__version__, lifespan=lifespan,
                  description="Visual relocalization: where a photo of a known scene was taken (a metric 6-DoF "
                              "camera pose), with sessions that track consecutive frames of one camera. "
                              "Format of the answers: docs/formats/localization_output.md; "
                              "the API: docs/formats/http_api.md.")
    metrics.gauge("sceneloc_queue_waiting", "Queries waiting for a worker.",
                  lambda: state["dispatcher"].waiting if "dispatcher" in state else 0)
    metrics.gauge("sceneloc_queue_running", "Queries a worker is localizing now.",
                  lambda: state["dispatcher"].running if "dispatcher" in state else 0)
    metrics.gauge("sceneloc_sessions", "Open sessions.", lambda: len(sessions))
    metrics.gauge("sceneloc_sessions_dropped_total", "Sessions dropped because the limit was reached (the least "
                  "recently used first).", lambda: sessions.dropped, "counter")
    metrics.gauge("sceneloc_sessions_expired_total", "Sessions expired after their timeout.", lambda: sessions.expired,
                  "counter")
    metrics.gauge("process_resident_memory_bytes", "Resident memory of the service's process.",
                  metrics_mod.resident_bytes)
    bearer = HTTPBearer(auto_error=False, description="the token given to sceneloc serve --token (or SCENELOC_TOKEN)")

    # Depends in the default, not in Annotated: these annotations are strings, and ``bearer`` is a local name
    async def check_token(credentials: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:
        if config.token is None:
            return
        # compare_digest: the time taken does not tell how much of a guess was right
        if credentials is None or not hmac.compare_digest(credentials.credentials.encode(), config.token.encode()):
            raise ApiError(401, "unauthorized", "missing or wrong bearer token (Authorization: Bearer TOKEN)",
                           {"WWW-Authenticate": "Bearer"})

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, e: ApiError) -> JSONResponse:
        metrics.inc("sceneloc_rejected_total", str(e.status), e.code)
        return JSONResponse({"error": e.code, "message": e.message, "request_id": _request_id(request)}, e.status,
                            headers=e.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_request: Request, e: RequestValidationError) -> JSONResponse:
        return await _api_error(_request, ApiError(422, "bad_parameter", _first_error(e.errors())))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_request: Request, e: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(e.status_code, "http_error")
        return await _api_error(_request, ApiError(e.status_code, code, str(e.detail), getattr(e, "headers", None)))

    # outermost but for Starlette's own error middleware: every answer gets its id, and an unexpected exception is
    # logged with it and answered without its text (which may name the server's files or data)
    app.add_middleware(RequestIds, on_internal=lambda: metrics.inc("sceneloc_rejected_total", "500", "internal"))

    @app.get("/healthz", response_model=HealthResponse, tags=["service"])
    async def healthz() -> dict:
        """Liveness and load; needs no token (for probes)."""
        d = state.get("dispatcher")
        return {"status": "ok", "scenes": len(scenes), "workers": workers, "threads_per_worker": threads_per_worker,
                "queue_waiting": d.waiting if d else 0, "queue_limit": config.max_queue, "sessions": len(sessions)}

    @app.get("/metrics", response_class=PlainTextResponse, dependencies=[Depends(check_token)], tags=["service"],
             responses={200: {"content": {metrics_mod.CONTENT_TYPE: {}}}, **_error_responses(401)})
    async def get_metrics() -> PlainTextResponse:
        """Prometheus text format: queries, failures by reason, latency histograms per scene, queue, sessions."""
        return PlainTextResponse(metrics.render(), media_type=metrics_mod.CONTENT_TYPE)

    @app.get("/v1/scenes", response_model=ScenesResponse, dependencies=[Depends(check_token)], tags=["scenes"],
             responses=_error_responses(401))
    async def list_scenes() -> dict:
        """The scenes served: names, training image sizes, map bytes, model metadata."""
        return {"scenes": [s.describe() for s in scenes.values()]}

    @app.delete("/v1/scenes/{scene}/sessions/{session}", status_code=204, dependencies=[Depends(check_token)],
                tags=["scenes"], responses=_error_responses(401, 404))
    async def close_session(scene: str, session: str) -> None:
        """End a session (it would expire by itself after the session timeout)."""
        _scene(scene)
        if not sessions.close(scene, session):
            raise ApiError(404, "unknown_session", f"session {session!r} of scene {scene!r} is not open")

    @app.post("/v1/scenes/{scene}/localize", response_model=LocalizeResponse, dependencies=[Depends(check_token)],
              tags=["scenes"], openapi_extra=_request_body_spec(config),
              responses=_error_responses(400, 401, 404, 408, 413, 415, 422, 503))
    async def localize(scene: str, request: Request, params: Annotated[LocalizeParams, Query()]) -> dict:
        """Localize one image of a scene: the camera's pose, or the reason there is none.

        Send the image (JPEG or PNG) as the body with its Content-Type, or as the field ``image`` of a multipart
        form (which may carry the parameters as fields too). With ``session`` the service tracks the camera
        across the session's frames: a motion prior from its last poses, full relocalization where the prior
        disagrees (``prior_used``, ``fallback`` in the result)."""
        t0 = time.perf_counter()
        sc = _scene(scene)
        media_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if media_type not in (*RAW_TYPES, MULTIPART):
            raise ApiError(415, "unsupported_media_type",
                           f"Content-Type {media_type or '(none)'!r}: send the image as image/jpeg or image/png "
                           f"(or application/octet-stream), or as the field 'image' of multipart/form-data")
        body = await _read_body(request, config.max_bytes, config.body_timeout)
        name = params.name
        if media_type == MULTIPART:
            body, part_type, filename, params = await _parse_form(request, body, params)
            media_type = part_type if part_type in MEDIA_TYPES else None
            name = name or params.name or (filename or "")[:256]  # the client's file name, as the name param
        elif media_type == "application/octet-stream":
            media_type = None
        name = name or "upload"
        session = params.session
        dispatcher: Dispatcher = state["dispatcher"]
        try:
            future = dispatcher.submit(lambda: _run_query(sc, body, media_type, params, name, sessions, config),
                                       key=(scene, session) if session else None)
        except QueueFull as e:
            raise ApiError(503, "queue_full", f"{dispatcher.waiting} queries are waiting (the limit, "
                           f"--max-queue); retry after {e.retry_after_s} s",
                           {"Retry-After": str(e.retry_after_s)}) from None
        answer: _Answer = await asyncio.wrap_future(future)
        res = answer.result
        metrics.inc("sceneloc_queries_total", scene, res.status)
        if not res.ok:
            metrics.inc("sceneloc_failures_total", scene, metrics_mod.failure_kind(res.reason))
        if session:
            metrics.inc("sceneloc_session_queries_total", scene,
                        "used" if res.prior_used else "fallback" if res.fallback else "none")
        metrics.observe("sceneloc_localize_seconds", answer.seconds, scene)
        metrics.observe("sceneloc_query_seconds", time.perf_counter() - t0, scene)
        answer.doc["session_new"] = answer.session_new
        return answer.doc

    def _scene(name: str) -> Scene:
        if name not in scenes:
            raise ApiError(404, "unknown_scene", f"no scene {name!r} (this service has: {', '.join(scenes)})")
        return scenes[name]

    app.state.metrics, app.state.sessions = metrics, sessions  # for tests and embedding
    return app


class RequestIds:
    """ASGI middleware: a request id (uuid4 hex) for every HTTP request, in ``request.state.request_id`` and in
    every answer's ``X-Request-ID`` header. An exception no route turned into an error answer is logged
    (``logger.exception``: the traceback) under that id, and the client gets 500 ``internal`` with the id only."""

    def __init__(self, app, on_internal: Callable[[], None] = lambda: None):
        self.app, self.on_internal = app, on_internal

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        started = False

        async def send_with_id(message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                MutableHeaders(scope=message).append(REQUEST_ID_HEADER, rid)
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception:
            logger.exception("request %s (%s %s) failed", rid, scope.get("method"), scope.get("path"))
            self.on_internal()
            if started:  # half an answer is out: only closing the connection is left (uvicorn does)
                raise
            await JSONResponse({"error": "internal", "message": f"internal error (request id {rid}: the service's "
                                f"log has the details)", "request_id": rid}, 500,
                               headers={REQUEST_ID_HEADER: rid})(scope, receive, send)


def _request_id(request: Request) -> str | None:
    return getattr(request.state, "request_id", None)


def _run_query(scene: Scene, body: bytes, media_type: str | None, params: LocalizeParams, name: str,
               sessions: SessionStore, config: ServeConfig) -> _Answer:
    """A worker thread's part: decode, check the intrinsics, localize (tracking in a session)."""
    t0 = time.perf_counter()
    try:
        image = decode_image(body, name, config.max_pixels, media_type)
    except UploadError as e:
        raise ApiError(UPLOAD_ERROR_STATUS.get(e.code, 400), e.code, str(e)) from None
    h, w = image.rgb.shape[:2]
    K = params.K_for(w, h)
    if K is not None:
        try:
            check_intrinsics(K, w, h, f"{name}: intrinsics (given)")
        except InputError as e:
            raise ApiError(400, "bad_intrinsics", str(e)) from None
    query = params.scene_query(name)  # a scene's calibration: the localizer weighs it as for a file of that scene
    if query is not None:
        try:
            check_intrinsics(query.scene_K, *query.scene_size, f"{name}: intrinsics (scene)")
        except InputError as e:
            raise ApiError(400, "bad_intrinsics", str(e)) from None
    loc = scene.localizer
    new = False
    if params.session:
        track, new = sessions.get(scene.name, params.session)
        res = track.localize(loc, image, K=K, name=name, query=query)
    else:
        res = loc.localize(image, K=K, name=name, query=query)
    if res.bad_input:  # e.g. no intrinsics for this image's aspect ratio
        raise ApiError(400, "bad_input", res.reason)
    doc = to_json([res], scene.path.name, loc.threshold_px, loc.precision, loc.refine)
    doc["scene"], doc["session"] = scene.name, params.session
    return _Answer(doc, res, new, time.perf_counter() - t0)


async def _read_body(request: Request, limit: int, timeout_s: float) -> bytes:
    """The whole body, refused past ``limit`` bytes (413) or when it takes longer than ``timeout_s`` (408: a client
    that trickles its bytes would hold a connection and its buffer for as long as it likes)."""
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limit:
        raise ApiError(413, "too_large", f"request body of {int(length)} bytes is over the limit of {limit} "
                                         f"(--max-bytes)")
    chunks: list[bytes] = []
    size = 0

    async def read() -> None:
        nonlocal size
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise ApiError(413, "too_large", f"request body over the limit of {limit} bytes (--max-bytes)")
            chunks.append(chunk)

    try:
        await asyncio.wait_for(read(), timeout_s)
    except asyncio.TimeoutError:
        raise ApiError(408, "timeout", f"the request body did not arrive within {timeout_s:g} s "
                                       f"(--body-timeout)") from None
    return b"".join(chunks)


async def _parse_form(request: Request, body: bytes, params: LocalizeParams
                      ) -> tuple[bytes, str | None, str | None, LocalizeParams]:
    """(image bytes, the part's content type, its file name, the parameters with the form's fields merged in)."""

    async def stream() -> AsyncIterator[bytes]:
        yield body

    try:
        form = await MultiPartParser(request.headers, stream(), max_files=1, max_fields=MAX_FORM_FIELDS,
                                     max_part_size=1024).parse()
    except MultiPartException as e:
        raise ApiError(400, "bad_form", f"multipart form: {e.message}") from None
    try:  # the form's files are closed whatever happens (they may be spooled to disk)
        image = form.get("image")
        if not isinstance(image, UploadFile):
            raise ApiError(400, "bad_form", "multipart form: no file field 'image'")
        fields = {k: v for k, v in form.multi_items() if k != "image" and isinstance(v, str)}
        given = params.model_dump(exclude_none=True)
        both = sorted(set(fields) & set(given))
        if both:
            raise ApiError(400, "bad_form", f"multipart form: {', '.join(both)} given both in the URL and the form")
        try:
            merged = LocalizeParams.model_validate({**given, **fields})
        except ValidationError as e:
            raise ApiError(422, "bad_parameter", _first_error(e.errors())) from None
        data = await image.read()
    finally:
        await form.close()
    part_type = (image.content_type or "").split(";")[0].strip().lower() or None
    return data, part_type, image.filename, merged


def _first_error(errors) -> str:
    """One line from pydantic's errors: where and what (the first of them, and how many more)."""
    errors = list(errors)
    if not errors:
        return "invalid request"
    e = errors[0]
    where = ".".join(str(p) for p in e.get("loc", ()) if p not in ("query", "body"))
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{where + ': ' if where else ''}{e.get('msg', 'invalid')}{more}"


def _request_body_spec(config: ServeConfig) -> dict:
    """The request body FastAPI cannot infer (the route reads raw bytes itself, with limits)."""
    binary = {"schema": {"type": "string", "format": "binary"}}
    form = {"type": "object", "required": ["image"],
            "properties": {"image": {"type": "string", "format": "binary", "description": "JPEG or PNG"},
                           **{k: {"type": "number"} for k in ("fx", "fy", "cx", "cy", "focal", "fov")},
                           **{k: {"type": "integer"} for k in ("scene_width", "scene_height")},
                           "session": {"type": "string"}, "name": {"type": "string"}}}
    return {"requestBody": {
        "required": True,
        "description": f"The image, JPEG or PNG, at most {config.max_bytes} bytes and {config.max_pixels} pixels.",
        "content": {"image/jpeg": binary, "image/png": binary, "application/octet-stream": binary,
                    MULTIPART: {"schema": form}}}}
