"""``sceneloc serve``: load the scenes, size the worker threads to the cores, run uvicorn."""
from __future__ import annotations

import logging
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import uvicorn
from threadpoolctl import threadpool_limits

from sceneloc.errors import InputError
from sceneloc.runtime import cpu_threads
from sceneloc.serve.app import create_app
from sceneloc.serve.config import ServeConfig
from sceneloc.serve.scenes import Scene, load_scenes


@dataclass
class Service:
    """A ready service: its scenes, its uvicorn server, and how it uses the cores."""

    scenes: dict[str, Scene]
    server: uvicorn.Server
    workers: int
    threads_per_worker: int
    _blas_limit: Any = field(default=None, repr=False)

    def run(self, sock: socket.socket | None = None) -> None:
        """Serve until interrupted (or ``server.should_exit``); ``sock``: an already bound socket. The process's
        BLAS threads are as before afterwards (a service embedded in another program, the tests)."""
        try:
            self.server.run(sockets=[sock] if sock is not None else None)
        finally:
            if self._blas_limit is not None:
                self._blas_limit.restore_original_limits()


def plan_threads(config: ServeConfig) -> tuple[int, int]:
    """(workers, torch threads per worker) with workers x threads <= cores where the flags leave it open."""
    cores = cpu_threads()
    workers = config.workers or cores
    threads = config.threads or max(1, cores // workers)
    return workers, threads


def build_service(model_or_dir: str | Path, config: ServeConfig) -> Service:
    """Load every scene (InputError on a bad model file), set the thread counts, make the app and its server."""
    config.check()
    workers, threads = plan_threads(config)
    # one pool size for the process: every worker thread's torch calls get ``threads`` OpenMP threads
    torch.set_num_threads(threads)
    # numpy's and OpenCV's OpenBLAS on one thread for good: the localizer limits it per query too, but with several
    # workers one query's limit would end while another runs (docs/experiments/2026-12-18_one-blas-thread.md)
    blas_limit = threadpool_limits(1, user_api="blas")
    scenes = load_scenes(model_or_dir, device=config.device, precision=config.precision, refine=config.refine,
                         threshold_px=config.threshold)
    app = create_app(scenes, config, workers, threads)
    uv = uvicorn.Config(app, host=config.host, port=config.port, limit_concurrency=config.max_connections,
                        access_log=config.access_log, log_level="info", server_header=False)
    return Service(scenes, uvicorn.Server(uv), workers, threads, blas_limit)


def log_to_stderr() -> None:
    """The service's own log (``sceneloc.serve``: a failed request's traceback under its request id) on stderr,
    beside uvicorn's; once per process."""
    log = logging.getLogger("sceneloc.serve")
    if not log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(asctime)s sceneloc serve: %(levelname)s: %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)


def listen_socket(host: str, port: int) -> socket.socket:
    """A socket bound to host:port (port 0: a free one), for uvicorn; InputError where it cannot be had (the port is
    taken, the address is not this machine's), one line instead of uvicorn's exit."""
    try:
        family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
        # IPPROTO_TCP, not 0: asyncio sets TCP_NODELAY on accepted connections only where the listening socket says
        # TCP, and without it every answer waited 40 ms for the client's delayed ACK (Nagle; 44 ms against 2 ms a
        # request, docs/experiments/2026-12-18_serve-load.md)
        sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
    except OSError as e:
        raise InputError(f"--host {host} --port {port}: cannot listen there ({e.strerror or e})") from None
    return sock


def announce(service: Service, config: ServeConfig, port: int | None = None, out=sys.stderr) -> None:
    names = ", ".join(f"{s.name} ({s.localizer.refine}, {s.localizer.precision})" for s in service.scenes.values())
    auth = "bearer token required" if config.token else "no token (anyone who can connect may query)"
    print(f"sceneloc serve: {len(service.scenes)} scene(s): {names}; {service.workers} worker(s) x "
          f"{service.threads_per_worker} torch thread(s); {auth}; http://{config.host}:{port or config.port}/docs",
          file=out, flush=True)
    if service.workers * service.threads_per_worker > cpu_threads():
        print(f"sceneloc serve: warning: {service.workers} workers x {service.threads_per_worker} threads is more "
              f"than the {cpu_threads()} cores: queries will slow each other down", file=out)
