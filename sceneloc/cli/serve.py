"""``sceneloc serve MODEL_OR_DIR``: relocalization as an HTTP service (FastAPI + uvicorn; docs/formats/http_api.md)."""
from __future__ import annotations

import argparse
import os

from sceneloc.cli.common import add_config_arguments, config_values
from sceneloc.errors import InputError
from sceneloc.serve.config import ServeConfig

TOKEN_ENV = "SCENELOC_TOKEN"  # a secret in the environment stays out of `ps` listings and shell history


def add_parser(sub) -> None:
    p = sub.add_parser("serve", help="relocalization as an HTTP service, with sessions that track",
                       description="Serve one model (a scene) or every model in a folder (one scene each, named by "
                                   "the file's stem) over HTTP: POST /v1/scenes/SCENE/localize with a JPEG or PNG. "
                                   "API: docs/formats/http_api.md; interactive docs at /docs.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("model", metavar="MODEL_OR_DIR", help="a model file written by `sceneloc train`, or a folder of them")
    add_config_arguments(p, ServeConfig, skip=("access_log",))
    p.add_argument("--access-log", action="store_true", help=ServeConfig.__dataclass_fields__["access_log"].metadata["help"])
    p.set_defaults(func=run)


def run(args) -> int:
    # imported here, not at the top: FastAPI and uvicorn are an optional extra, and every other command must
    # work without them
    try:
        from sceneloc.serve.server import announce, build_service, listen_socket, log_to_stderr
    except ImportError as e:
        raise InputError(f"sceneloc serve needs FastAPI and uvicorn ({e.name} is missing): "
                         f"pip install -e \".[serve]\"") from None
    values = config_values(args, ServeConfig, skip=("access_log",))
    config = ServeConfig(**values, access_log=args.access_log)
    if config.token is None and os.environ.get(TOKEN_ENV):
        config.token = os.environ[TOKEN_ENV]
    config.check()
    sock = listen_socket(config.host, config.port)  # first: a taken port fails before the models load
    log_to_stderr()
    service = build_service(args.model, config)
    announce(service, config, port=sock.getsockname()[1])
    service.run(sock)
    return 0
