"""The server: the listening socket, uvicorn and its workers, the signals that stop it."""

from __future__ import annotations

import json
import os
import signal
import socket
from collections.abc import Callable
from dataclasses import asdict
from numbers import Integral

from fastapi import FastAPI

from ..errors import InputError, QpgError
from .app import create_app
from .settings import SETTINGS_ENV, ServeSettings, check_positive


def app_from_environment() -> FastAPI:
    """The app of a uvicorn worker process, from the settings ``serve`` put in the environment."""
    settings = json.loads(os.environ[SETTINGS_ENV])
    return create_app(
        settings.pop("db"),
        **{k: settings[k] for k in ("max_seconds", "max_upload_mb", "queue", "warm_up")},
    )


def _listen(host: str, port: int) -> socket.socket:
    """Bind the listening socket here, so that a port in use is one line, not a traceback."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise QpgError(
            f"cannot listen on {host}:{port}: {exc.strerror or exc}",
            hint="choose another --port, or stop the program that uses it",
        ) from None
    sock.set_inheritable(True)
    return sock


def serve(
    db: str | os.PathLike[str] | None = None,
    *,
    host: str = "127.0.0.1",
    port: int = 8000,
    workers: int = 1,
    max_seconds: float = 300.0,
    max_upload_mb: float = 50.0,
    queue: int = 8,
    shutdown_timeout: float = 30.0,
    echo: Callable[[str], None] = print,
    log_level: str = "info",
) -> None:
    """Run the server until SIGTERM or SIGINT, then let the requests it holds finish; returns.

    Parameters
    ----------
    db : path, optional
        The database; else ``$QPG_DB``, else the only ``*.h5`` in ``./db/``. Checked before
        the port is bound.
    host, port : str, int
        Where to listen; 127.0.0.1 (this machine only) unless told otherwise. Port 0 takes a
        free one (said at start).
    workers : int
        Worker processes, each with its own database handle, models and queue.
    max_seconds, max_upload_mb, queue
        See :func:`create_app`.
    shutdown_timeout : float
        Seconds the requests held at SIGTERM or SIGINT (uploading, queued or matching) get to
        finish; those still open then get 503 and are closed, and the server exits once a match
        already running has ended (it cannot be interrupted).
    echo : callable
        Where the start-up lines go.
    """
    import uvicorn

    from ..database import locate_database, open_database

    if isinstance(port, bool) or not isinstance(port, Integral) or not 0 <= port <= 65535:
        raise InputError(
            f"port {port!r} is outside 0 to 65535",
            hint="give --port a whole number from 1 to 65535, or 0 for any free one",
        )
    if isinstance(workers, bool) or not isinstance(workers, Integral) or workers < 1:
        raise InputError(f"workers {workers!r} is not a whole number of 1 or more")
    check_positive(shutdown_timeout, "shutdown_timeout", example=30, zero=True)
    limits = {"max_seconds": max_seconds, "max_upload_mb": max_upload_mb, "queue": queue}
    ServeSettings(db="", **limits)  # checks them, before the database is looked for
    path = locate_database(db).resolve()
    open_database(path).close()  # a bad file is one line now, not a worker's traceback
    sock = _listen(host, port)
    bound = sock.getsockname()[1]
    where = "this machine only" if host in ("127.0.0.1", "localhost", "::1") else "the network"
    echo(
        f"qpg serve: {path} on http://{host}:{bound}/ ({where}; {workers} worker"
        f"{'s' if workers > 1 else ''}, queue {queue} each); stop with Ctrl-C or SIGTERM"
    )
    if where == "this machine only":
        echo("qpg serve: listening on the loopback address; --host 0.0.0.0 serves other machines")
    settings = ServeSettings(db=str(path), **limits)
    os.environ[SETTINGS_ENV] = json.dumps(asdict(settings))
    config = uvicorn.Config(
        "qpg_cli.serve:app_from_environment",
        factory=True,
        workers=workers,
        log_level=log_level,
        # after SIGTERM the requests in flight get this long, then uvicorn cancels those still
        # open (503, in match()): unbounded, a client stalled mid-upload keeps the server up
        timeout_graceful_shutdown=float(shutdown_timeout),
        timeout_worker_healthcheck=120,  # a worker loading torch and the models answers late
    )
    # uvicorn re-raises the signal it stopped on once it is done; with these handlers that
    # is a no-op, so a stop by signal ends here and the command exits 0.
    previous = {s: signal.signal(s, _stopped) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        if workers == 1:
            uvicorn.Server(config).run(sockets=[sock])
        else:
            from uvicorn.supervisors import Multiprocess

            Multiprocess(config, sockets=[sock]).run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        sock.close()
    echo("qpg serve: stopped")


def _stopped(signum: int, frame: object) -> None:
    pass
