"""The ASGI application of one worker: its routes, and the OpenAPI description of its body."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import json
import os
import re
from collections.abc import AsyncIterator
from dataclasses import asdict
from importlib import resources
from pathlib import Path

# FastAPI reads the handlers' annotations, so these are module names
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from fastapi_offline import FastAPIOffline
from starlette.exceptions import HTTPException

from .character import add_character_routes
from .form import _client_name, receive_form
from .httperror import HttpError, _bad
from .options import (
    OPTION_FILES,
    format_schema,
    options_schema,
    parse_options,
    query_flag,
    query_format,
)
from .settings import ServeSettings, log
from .worker import MatchWorker

#: Media types of the page's files, by suffix (``LICENSE``: none).
_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".md": "text/plain; charset=utf-8",
    "": "text/plain; charset=utf-8",
}


def _web_files() -> dict[str, str]:
    """The page and its assets, served from the package (``src/qpg_cli/web``, the vendored
    modules in ``web/vendor`` included): path below ``web`` -> media type."""
    found: dict[str, str] = {}

    def walk(folder, prefix: str) -> None:
        for entry in folder.iterdir():
            if entry.is_dir():
                walk(entry, f"{prefix}{entry.name}/")
            elif Path(entry.name).suffix in _TYPES:
                found[prefix + entry.name] = _TYPES[Path(entry.name).suffix]

    walk(resources.files("qpg_cli") / "web", "")
    return found


_ASSETS = _web_files()

#: The page's inline import map (which file ``three`` and ``@pixiv/three-vrm`` are): the one
#: inline script the page's Content-Security-Policy allows, by its hash.
_IMPORT_MAP = re.compile(r'<script type="importmap">(.*?)</script>', re.DOTALL)


def _page_headers() -> dict[str, str]:
    """The page loads nothing from elsewhere (no CDN: it works offline); the recording, the
    speech it plays and the avatar a user drops in are ``blob:`` URLs of the page itself."""
    html = _asset("index.html").decode("utf-8")
    hashes = "".join(
        f" 'sha256-{base64.b64encode(hashlib.sha256(m.encode()).digest()).decode()}'"
        for m in _IMPORT_MAP.findall(html)
    )
    return {
        "Content-Security-Policy": f"default-src 'self'; script-src 'self'{hashes}; "
        "media-src 'self' blob:; img-src 'self' data: blob:; connect-src 'self' data: blob:; "
        "object-src 'none'; base-uri 'none'",
        "X-Content-Type-Options": "nosniff",
        "Cache-Control": "no-cache",
    }


#: Query parameters of ``POST /v1/match``: the two flags, and the response's format.
QUERY_FLAGS = ("trace", "view")
QUERY_OPTIONS = (*QUERY_FLAGS, "format")


def _asset(name: str) -> bytes:
    return resources.files("qpg_cli").joinpath("web", *name.split("/")).read_bytes()


def _match_body() -> dict:
    """The request body of ``POST /v1/match`` as OpenAPI describes it (read as a stream): the
    files, and the option fields made from :class:`~qpg_cli.options.MatchOptions` (those that
    are files, such as ``target``, as file uploads)."""
    return {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["speech"],
                    "properties": {
                        "speech": {
                            "type": "string",
                            "format": "binary",
                            "description": "The recording, any format qpg match reads.",
                        },
                        "transcript": {
                            "type": "string",
                            "format": "binary",
                            "description": "TextGrid, start/end/word TSV, gentle JSON or "
                            "plain text: a file, or the text itself.",
                        },
                        **options_schema(),
                    },
                }
            }
        },
    }


def create_app(
    db: str | os.PathLike[str],
    *,
    max_seconds: float = 300.0,
    max_upload_mb: float = 50.0,
    queue: int = 8,
    warm_up: bool = True,
) -> FastAPI:
    """The ASGI application of one worker (a FastAPI app).

    Parameters
    ----------
    db : path
        The database; opened, with its tables and models loaded, when the app starts (its
        lifespan), before the server accepts connections.
    max_seconds : float
        Longest recording accepted (413 beyond).
    max_upload_mb : float
        Largest request body accepted, MiB (413 beyond).
    queue : int
        Requests that may wait while one is matched (503 with Retry-After beyond).
    warm_up : bool
        Load every table, model and kernel at start by a synthetic match.

    Returns
    -------
    FastAPI
    """
    from .. import __version__
    from ..audio import audio_info
    from ..errors import AudioError

    settings = ServeSettings(
        db=str(db),
        max_seconds=float(max_seconds),
        max_upload_mb=float(max_upload_mb),
        queue=int(queue),
        warm_up=warm_up,
    )
    worker = MatchWorker(settings)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        worker.start()
        try:
            yield
        finally:
            worker.stop()

    # FastAPI's own /docs and /redoc pages load their scripts from a CDN; FastAPIOffline serves
    # the same pages with the scripts bundled in its package, so they work offline
    app = FastAPIOffline(
        title="qpg",
        version=__version__,
        summary="Speech-driven gestures by quantized, phase-guided motion matching.",
        lifespan=lifespan,
    )
    app.state.worker = worker

    def error_response(exc: HttpError) -> JSONResponse:
        return JSONResponse({"error": exc.message}, status_code=exc.status, headers=exc.headers)

    @app.exception_handler(HttpError)
    async def _http_error(request: Request, exc: HttpError) -> JSONResponse:
        return error_response(exc)

    @app.exception_handler(HTTPException)
    async def _starlette_error(request: Request, exc: HTTPException) -> JSONResponse:
        text = f"error: {request.url.path}: {str(exc.detail).lower()}"
        return error_response(HttpError(exc.status_code, text, dict(exc.headers or {})))

    @app.exception_handler(Exception)
    async def _bug(request: Request, exc: Exception) -> JSONResponse:
        # the traceback goes to the server's log (uvicorn logs it); the client gets one line
        text = f"error: internal error ({type(exc).__name__}; the server's log has the details)"
        return error_response(HttpError(500, text))

    page_headers = _page_headers()

    @app.get("/", include_in_schema=False)
    async def page() -> Response:
        return Response(
            _asset("index.html"), media_type=_ASSETS["index.html"], headers=page_headers
        )

    @app.get("/static/{name:path}", include_in_schema=False)
    async def static(name: str) -> Response:
        if name not in _ASSETS or name == "index.html":
            raise HttpError(404, f"error: /static/{name}: no such file")
        return Response(_asset(name), media_type=_ASSETS[name], headers=page_headers)

    add_character_routes(app, worker, settings)

    @app.get("/healthz", summary="The worker is alive.")
    async def healthz() -> dict:
        return {"ok": True}

    @app.get("/readyz", summary="The database and models are loaded (503 until then).")
    async def readyz() -> JSONResponse:
        state = {
            "ready": worker.ready,
            "pid": os.getpid(),
            "running": worker.running,
            "queued": worker.pending - worker.running,
            "capacity": worker.capacity,
            "served": worker.served,
        }
        return JSONResponse(state, status_code=200 if worker.ready else 503)

    @app.get("/v1/info", summary="The database summary qpg info prints, as JSON.")
    async def info() -> dict:
        return {
            "qpg_version": __version__,
            **(worker.info or {}),
            "limits": {k: v for k, v in asdict(settings).items() if k != "db"},
        }

    @app.post(
        "/v1/match",
        summary="Gestures for a recording (and its transcript), as BVH, BEAT2 npz or VRMA.",
        description="A multipart form: the file `speech`, optionally `transcript` (a file or the "
        "text) and the options of `qpg match` named as fields (`no_audio=1`; `target` and "
        "`joint_map` as file uploads). Returns the BVH as text/plain, byte-identical to qpg "
        "match's for the same inputs and options; with `?format=npz` a BEAT2 npz "
        "(application/octet-stream, from a BEAT2 database) and with `?format=vrma` VRM "
        "Animation (model/gltf-binary), the bytes of qpg match -o out.npz / out.vrma; with "
        "`?trace=1` and/or `?view=1`, JSON `{bvh, trace, view, warnings}` (`view`: joint "
        "positions per frame for the page). Bad input: 400 with `{error}`, the line qpg match "
        "prints; too large or too long: 413; queue full: 503 with Retry-After.",
        openapi_extra={"requestBody": _match_body(), "parameters": [format_schema()]},
        responses={
            200: {
                "content": {
                    "text/plain": {},
                    "application/json": {},
                    "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
                    "model/gltf-binary": {"schema": {"type": "string", "format": "binary"}},
                }
            },
            400: {"description": "Bad input: `{error}`, one line."},
            413: {"description": "Body or recording too large."},
            503: {"description": "Queue full (Retry-After), or the worker is starting."},
        },
    )
    async def match(request: Request) -> Response:
        query = dict(request.query_params)
        unknown = sorted(set(query) - set(QUERY_OPTIONS))
        if unknown:
            raise _bad(
                f"unknown query parameter {', '.join(repr(u) for u in unknown)}",
                f"the query parameters are {', '.join(QUERY_OPTIONS)}",
            )
        trace, view = (query_flag(name, query.get(name, "0")) for name in QUERY_FLAGS)
        fmt = query_format(query.get("format", "bvh"))
        if fmt.binary and (trace or view):
            raise _bad(
                f"format={fmt.name} is binary, and trace=1 or view=1 asks for JSON holding a BVH",
                f"ask for the {fmt.name} and the trace in two requests: the same inputs give "
                "the same motion",
            )
        worker.admit()
        try:
            with worker.request_folder() as folder:
                form = await receive_form(request, folder, max_bytes=settings.max_bytes)
                uploads = {k: path for k, (_, path) in form.files.items() if k in OPTION_FILES}
                options = parse_options(form.fields, uploads)  # an unknown field is named first
                if "speech" not in form.files:
                    raise _bad(
                        "no speech recording in the form",
                        "send the recording as the file field 'speech'",
                    )
                shown, speech = form.files["speech"]
                try:
                    seconds = audio_info(speech).duration
                except AudioError:
                    seconds = 0.0  # the match says why, in the CLI's words
                if seconds > settings.max_seconds:
                    raise HttpError(
                        413,
                        f"error: {shown}: is {seconds:.1f} s long, this server takes at most "
                        f"{settings.max_seconds:g} s (split the recording, or start qpg serve "
                        "with a larger --max-seconds)",
                    )
                result = await worker.run(
                    lambda: worker.match(folder, form, options, fmt=fmt, trace=trace, view=view)
                )
        except asyncio.CancelledError:
            # uvicorn cancels what is still open when the server's --shutdown-timeout has passed
            # (a client stalled mid-upload, a long queue): a 503 and one line in the log, not a
            # traceback; the cancellation ends here, so it is undone for the rest of the task
            task = asyncio.current_task()
            if task is not None:
                task.uncancel()
            log.warning(
                "%s: the request was still open when the shutdown timeout ended; closed",
                _client_name(request),
            )
            raise HttpError(
                503,
                "error: the server stopped before this request was done (send it again)",
                {"Retry-After": "1"},
            ) from None
        finally:
            worker.leave()
        stem = Path(shown).stem or "speech"
        shown_as = "attachment" if fmt.binary else "inline"
        headers = {"Content-Disposition": f'{shown_as}; filename="{stem}{fmt.suffix}"'}
        if result["warnings"]:
            headers["X-Qpg-Warnings"] = json.dumps(result["warnings"])
        if fmt.binary:
            return Response(result["data"], media_type=fmt.media_type, headers=headers)
        if not (trace or view):
            return Response(result["bvh"], media_type=fmt.media_type, headers=headers)
        body = {"bvh": result["bvh"].decode("utf-8"), "warnings": result["warnings"]}
        for key in ("trace", "view"):
            if key in result:
                body[key] = result[key]
        return JSONResponse(body)

    return app
