"""The service's options (``sceneloc serve``'s flags, one per field: the options' one home)."""
from __future__ import annotations

from dataclasses import dataclass, field

from sceneloc.errors import InputError
from sceneloc.localization.config import LocalizerConfig
from sceneloc.options import same_option


def _opt(default, help: str, **kw):
    return field(default=default, metadata={"help": help, **kw})


@dataclass
class ServeConfig:
    """How ``sceneloc serve`` listens, how much work it takes on, what it accepts, and how it localizes."""

    host: str = _opt("127.0.0.1", "address to listen on (127.0.0.1: this machine only; 0.0.0.0: every interface)")
    port: int = _opt(8000, "TCP port")
    workers: int = _opt(0, "queries localized at once, each in its own thread (0: one per core)")
    threads: int = _opt(0, "torch threads per worker (0: cores / workers, at least 1, so that workers x threads "
                           "<= cores)")
    token: str | None = _opt(None, "require 'Authorization: Bearer TOKEN' on every request but /healthz and the "
                                   "API docs (default: the SCENELOC_TOKEN environment variable; unset: no check)",
                             type=str)
    max_queue: int = _opt(32, "queries waiting for a worker; beyond it the service answers 503 with Retry-After")
    max_bytes: int = _opt(10_000_000, "largest request body in bytes (413 beyond)")
    max_pixels: int = _opt(24_000_000, "largest image in pixels, checked from its header before decoding (413 beyond)")
    body_timeout: float = _opt(10.0, "seconds a client has to send its whole request body (408 beyond)")
    max_sessions: int = _opt(1024, "sessions kept; beyond it the least recently used is dropped")
    session_timeout: float = _opt(60.0, "seconds after its last frame that a session expires")
    max_connections: int = _opt(512, "open connections and requests at once; beyond it uvicorn answers 503")
    # the localizer's options again (LocalizerConfig's defaults and choices)
    precision: str = same_option(LocalizerConfig, "precision", "the encoder's arithmetic (as sceneloc localize "
                                                               "--precision)")
    refine: str = same_option(LocalizerConfig, "refine", "the last step of a query (as sceneloc localize --refine)")
    threshold: float = same_option(LocalizerConfig, "threshold_px", "RANSAC inlier threshold in pixels at 640-pixel "
                                                                     "width")
    device: str = _opt("auto", "where the networks run", choices=("auto", "cpu", "cuda"))
    access_log: bool = _opt(False, "log every request (uvicorn's access log); off by default: at hundreds of "
                                   "queries a second the log lines cost CPU the queries need",
                            type=lambda s: s.lower() in ("1", "true", "yes", "on"))

    def check(self) -> None:
        """InputError naming the flag where a value cannot work."""
        positive = {"max_queue": self.max_queue, "max_bytes": self.max_bytes, "max_pixels": self.max_pixels,
                    "body_timeout": self.body_timeout, "max_sessions": self.max_sessions,
                    "session_timeout": self.session_timeout, "max_connections": self.max_connections,
                    "threshold": self.threshold}
        for name, value in positive.items():
            if not value > 0:
                raise InputError(f"--{name.replace('_', '-')} {value}: must be positive")
        for name, value in {"workers": self.workers, "threads": self.threads}.items():
            if value < 0:
                raise InputError(f"--{name} {value}: must be 0 (automatic) or more")
        if not 0 <= self.port <= 65535:
            raise InputError(f"--port {self.port}: must be in 0..65535")
        if self.token is not None and not self.token.strip():
            raise InputError("--token: empty")
