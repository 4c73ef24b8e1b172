"""``qpg serve``: gestures over HTTP, and a browser page to try and watch them.

An ASGI application (FastAPI on uvicorn). Every worker process opens the database and loads its
tables and models once, before it accepts a connection, by matching a short synthetic utterance
(so that the first request pays for nothing more than its own work); ``GET /readyz`` then answers
200. The server keeps no state between requests: any worker or replica gives the same bytes for
the same request, so several of them can stand behind any HTTP load balancer.

Matching runs one request at a time per worker, in one thread of its own (the matcher's
database file, caches and models serve one match at a time; numpy and torch use the cores
themselves), so that the event loop goes on answering the page, the health checks and the queue
while a match runs. At most ``queue`` more requests wait; a request beyond that gets 503 with
``Retry-After`` (seconds, from the recent match times) before its body is read.

Uploads stream to a private temporary folder of the worker (``mkdtemp``, mode 0700), one
subfolder per request that is removed when the request ends, whatever happens; the worker
removes the folder when it stops. Nothing is written anywhere else. A request's bad input gets a
4xx whose body, ``{"error": "error: ..."}``, is the one line ``qpg match`` prints for the same
file (its name as uploaded, not the temporary one); too large a body or too long a recording
gets 413.

On SIGTERM or SIGINT the server stops accepting connections, lets the requests it holds (running
and queued) finish, and exits with status 0. It waits ``--shutdown-timeout`` seconds at most:
the requests still open then (a client stalled mid-upload, say) get 503 and are closed.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import logging
import math
import os
import re
import shutil
import signal
import socket
import tempfile
import time
from collections.abc import AsyncIterator, Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from importlib import resources
from numbers import Integral, Real
from pathlib import Path
from typing import Any

import numpy as np

from ..constants import (
    DECODE_MODES,
    DEFAULT_DECODE,
    DEFAULT_ENGINE,
    ENGINES,
    FEATURE_FPS,
    FPS_RANGE,
)
from ..errors import MAX_SEED, InputError, QpgError, check_range, check_seed

try:  # the ``serve`` extra; FastAPI reads the handlers' annotations, so these are module names
    from fastapi import FastAPI, Request
    from fastapi.responses import JSONResponse, Response
    from fastapi_offline import FastAPIOffline
    from starlette.exceptions import HTTPException
    from starlette.requests import ClientDisconnect
except ImportError as exc:  # pragma: no cover - only without the extra
    raise QpgError(
        f"qpg serve needs FastAPI and uvicorn ({exc})",
        hint="install the serve extra: pip install 'qpg[serve]' (make install does)",
    ) from None

# uvicorn's own logger: its level and format are those of the server's other lines
log = logging.getLogger("uvicorn.error")

#: Environment variable through which ``serve`` hands its settings to uvicorn's worker processes.
SETTINGS_ENV = "QPG_SERVE_SETTINGS"

#: Largest text form field (a pasted transcript) kept in memory, bytes.
MAX_FIELD_BYTES = 1 << 20

#: The page and its assets, served from the package (``src/qpg_cli/web``), with their types.
_ASSETS = {
    "index.html": "text/html; charset=utf-8",
    "app.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
}

#: The page loads nothing from elsewhere (no CDN: it works offline); the recording and the
#: speech it plays are ``blob:`` URLs of the page itself.
_PAGE_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; media-src 'self' blob:; "
    "img-src 'self' data: blob:; connect-src 'self'; object-src 'none'; base-uri 'none'",
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-cache",
}


@dataclass(frozen=True)
class ServeSettings:
    """What one worker needs to know; the same for every worker of a server.

    Attributes
    ----------
    db : str
        The database file (read only; workers and replicas may share it).
    max_seconds : float
        Longest recording accepted (413 beyond).
    max_upload_mb : float
        Largest request body accepted, in MiB (413 beyond).
    queue : int
        Requests that may wait while one is matched; a request beyond gets 503.
    warm_up : bool
        Load everything at start-up by matching a short synthetic utterance (else on the first
        request).
    """

    db: str
    max_seconds: float = 300.0
    max_upload_mb: float = 50.0
    queue: int = 8
    warm_up: bool = True

    def __post_init__(self) -> None:
        # every way of making the settings (the CLI, create_app, the workers' environment) passes
        # here: NaN would turn the length limit off, and inf or NaN make every upload a 500
        check_positive(self.max_seconds, "max_seconds", example=300)
        check_positive(self.max_upload_mb, "max_upload_mb", example=50)
        if isinstance(self.queue, bool) or not isinstance(self.queue, Integral) or self.queue < 0:
            raise InputError(
                f"queue {self.queue!r} is not a whole number of 0 or more",
                hint="give --queue the requests that may wait per worker, e.g. 8",
            )

    @property
    def max_bytes(self) -> int:
        return int(self.max_upload_mb * 1024 * 1024)


def check_positive(value: object, name: str, *, example: float, zero: bool = False) -> float:
    """``value`` as a float, or an :class:`InputError` unless it is a finite number above 0.

    Parameters
    ----------
    value : object
        The setting as given.
    name : str
        Its keyword (``max_seconds``); the hint names the option (``--max-seconds``).
    example : float
        A value to suggest.
    zero : bool
        Accept 0 too.
    """
    number = isinstance(value, Real) and not isinstance(value, bool)
    if number and math.isfinite(value) and (value > 0 or (zero and value == 0)):  # type: ignore
        return float(value)  # type: ignore[arg-type]
    shown = f"{value:g}" if number else repr(value)
    raise InputError(
        f"{name} {shown} is not a finite number {'of 0 or more' if zero else 'above 0'}",
        hint=f"give --{name.replace('_', '-')} a number such as {example:g}",
    )


class HttpError(Exception):
    """A request that cannot be served: status, the one-line message, extra headers."""

    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = " ".join(message.split())
        self.headers = headers or {}


def _bad(message: str, hint: str | None = None) -> HttpError:
    return HttpError(400, f"error: {QpgError(message, hint=hint)}")


# ----------------------------------------------------------------------------------------------
# options: form fields named like the CLI's options


def _flag(name: str, text: str) -> bool:
    value = text.strip().lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise _bad(f"{name} must be true or false, not {text!r}", "send 1, true, on, 0, false or off")


# seed and fps are checked by the API's own checks, so that the lines are those of qpg match


def _seed(name: str, text: str) -> int:
    try:
        value: object = int(text.strip())
    except ValueError:
        value = text  # check_seed says it is not a whole number
    return check_seed(value, name=name)


def _fps(name: str, text: str) -> float:
    try:
        value: object = float(text.strip())
    except ValueError:
        value = text
    return check_range(value, name, *FPS_RANGE, unit=" frames per second")


def _choice(choices: tuple[str, ...]) -> Callable[[str, str], str]:
    """The parser of a field that takes one of ``choices`` (the CLI's choice list)."""

    def parse(name: str, text: str) -> str:
        value = text.strip()
        if value not in choices:
            raise _bad(f"{name} must be one of {', '.join(choices)}, not {text!r}")
        return value

    return parse


def _speaker(name: str, text: str) -> int:
    # whether the database has that speaker is the matcher's check, with the CLI's line
    try:
        return int(text.strip())
    except ValueError:
        raise _bad(f"{name} must be a speaker id (a whole number), not {text!r}") from None


#: Form field -> (parser, keyword of :meth:`qpg_cli.match.Matcher.match`, default). A capability
#: that adds a ``qpg match`` option adds its field here, under the option's name.
MATCH_OPTIONS: dict[str, tuple[Callable[[str, str], Any], str, Any]] = {
    "seed": (_seed, "seed", 0),
    "fps": (_fps, "fps", float(FEATURE_FPS)),
    "no_audio": (lambda n, t: not _flag(n, t), "use_audio", True),
    "no_text": (lambda n, t: not _flag(n, t), "use_text", True),
    "no_phase": (lambda n, t: not _flag(n, t), "use_phase", True),
    "engine": (_choice(ENGINES), "engine", DEFAULT_ENGINE),
    "decode": (_choice(DECODE_MODES), "decode", DEFAULT_DECODE),
    "speaker": (_speaker, "speaker", None),
}

#: Query parameters of ``POST /v1/match``.
QUERY_OPTIONS = ("trace", "view")

_FILE_FIELDS = ("speech", "transcript")


def parse_options(fields: dict[str, str]) -> dict[str, Any]:
    """Keyword arguments of :meth:`~qpg_cli.match.Matcher.match` from the form's option fields.

    Raises
    ------
    HttpError
        400 for an unknown field or a value the option does not take.
    """
    unknown = sorted(set(fields) - set(MATCH_OPTIONS))
    if unknown:
        raise _bad(
            f"unknown option {', '.join(repr(u) for u in unknown)}",
            f"the form fields are speech, transcript, {', '.join(MATCH_OPTIONS)}",
        )
    kwargs = {keyword: default for keyword, default in (v[1:] for v in MATCH_OPTIONS.values())}
    for name, text in fields.items():
        parser, keyword, _ = MATCH_OPTIONS[name]
        try:
            kwargs[keyword] = parser(name, text)
        except InputError as exc:
            raise HttpError(400, f"error: {exc}") from None
    return kwargs


# ----------------------------------------------------------------------------------------------
# the multipart form, streamed to the request's folder


_NAME_CHARS = re.compile(r"[^A-Za-z0-9._-]+")


def safe_name(filename: str, default: str) -> str:
    """A file name for an upload: the last path part, only ``[A-Za-z0-9._-]``, no leading dot."""
    name = re.split(r"[/\\]", filename)[-1]
    name = _NAME_CHARS.sub("_", name).lstrip(".")[-120:]
    return name or default


@dataclass
class UploadedForm:
    """A received form: text fields, and file fields saved as ``{field: (shown name, path)}``."""

    fields: dict[str, str] = field(default_factory=dict)
    files: dict[str, tuple[str, Path]] = field(default_factory=dict)


class _FormReader:
    """Callbacks of python-multipart's streaming parser: files to disk, fields to memory."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.form = UploadedForm()
        self.error: HttpError | None = None
        self.ended = False
        self._headers: dict[bytes, bytes] = {}
        self._field = b""
        self._value = b""
        self._name: str | None = None
        self._file = None
        self._buffer: bytearray | None = None
        self._seen: set[str] = set()

    def callbacks(self) -> dict[str, Callable[..., None]]:
        return {
            "on_part_begin": self._part_begin,
            "on_header_field": self._header_field,
            "on_header_value": self._header_value,
            "on_header_end": self._header_end,
            "on_headers_finished": self._headers_finished,
            "on_part_data": self._part_data,
            "on_part_end": self._part_end,
            "on_end": self._end,
        }

    def _fail(self, error: HttpError) -> None:
        if self.error is None:
            self.error = error

    def _part_begin(self) -> None:
        self._headers = {}
        self._name = None
        self._file = None
        self._buffer = None

    def _header_field(self, data: bytes, start: int, end: int) -> None:
        self._field += data[start:end]

    def _header_value(self, data: bytes, start: int, end: int) -> None:
        self._value += data[start:end]

    def _header_end(self) -> None:
        self._headers[self._field.strip().lower()] = self._value.strip()
        self._field = self._value = b""

    def _headers_finished(self) -> None:
        from python_multipart.multipart import parse_options_header

        _, options = parse_options_header(self._headers.get(b"content-disposition", b""))
        name = options.get(b"name", b"").decode("utf-8", "replace")
        if not name:
            self._fail(_bad("a form part has no name"))
            return
        if name in self._seen:
            self._fail(_bad(f"the form field {name!r} was sent twice", "send each field once"))
            return
        self._seen.add(name)
        self._name = name
        filename = options.get(b"filename")
        if filename is not None and name in _FILE_FIELDS:
            shown = safe_name(filename.decode("utf-8", "replace"), name)
            if not filename:  # a form whose file input was left empty: no file was chosen
                self._name = None
                return
            # each field its own subfolder, so that speech and transcript may share a name
            (self.folder / name).mkdir()
            path = self.folder / name / shown
            self.form.files[name] = (shown, path)
            self._file = open(path, "wb")  # noqa: SIM115 (closed at the part's end)
        else:
            self._buffer = bytearray()

    def _part_data(self, data: bytes, start: int, end: int) -> None:
        if self._file is not None:
            self._file.write(data[start:end])
        elif self._buffer is not None:
            if len(self._buffer) + end - start > MAX_FIELD_BYTES:
                self._fail(
                    HttpError(
                        413,
                        f"error: the form field {self._name!r} is over "
                        f"{MAX_FIELD_BYTES >> 20} MiB (send a long transcript as a file)",
                    )
                )
                self._buffer = None
                return
            self._buffer += data[start:end]

    def _part_end(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        elif self._buffer is not None and self._name is not None:
            if self._name == "transcript":
                if self._buffer.strip():  # an empty text box: no transcript
                    path = self.folder / "transcript"
                    path.write_bytes(bytes(self._buffer))
                    self.form.files["transcript"] = ("transcript", path)
            elif self._name == "speech":
                self._fail(_bad("the form field 'speech' must be a file, not text"))
            else:
                try:
                    self.form.fields[self._name] = bytes(self._buffer).decode("utf-8")
                except UnicodeDecodeError:
                    self._fail(_bad(f"the form field {self._name!r} is not UTF-8 text"))
        self._buffer = None

    def _end(self) -> None:
        self.ended = True

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


async def receive_form(request: Request, folder: Path, *, max_bytes: int) -> UploadedForm:
    """Stream a ``multipart/form-data`` body: file fields into ``folder``, others to memory.

    Raises
    ------
    HttpError
        413 when the body is over ``max_bytes`` (by its Content-Length, or while it streams);
        400 when it is not a complete multipart form, or the client left before sending it all
        (said in one line of the log: there is no one to answer).
    """
    from python_multipart.exceptions import MultipartParseError
    from python_multipart.multipart import MultipartParser, parse_options_header

    ctype, params = parse_options_header(request.headers.get("content-type", ""))
    if ctype != b"multipart/form-data" or not params.get(b"boundary"):
        raise _bad(
            "the request is not a multipart form",
            "POST multipart/form-data with the recording as the file field 'speech'",
        )
    too_large = HttpError(
        413,
        f"error: the request is over {max_bytes / 2**20:g} MiB, the most this server takes "
        "(send a shorter or compressed recording, or start qpg serve with a larger "
        "--max-upload-mb)",
    )
    length = request.headers.get("content-length", "")
    if length.isdigit() and int(length) > max_bytes:
        raise too_large
    reader = _FormReader(folder)
    received = 0
    try:
        parser = MultipartParser(params[b"boundary"], reader.callbacks())
        async for chunk in request.stream():
            received += len(chunk)
            if received > max_bytes:
                raise too_large
            parser.write(chunk)
            if reader.error is not None:
                raise reader.error
        parser.finalize()
    except MultipartParseError as exc:
        raise _bad(f"the multipart form cannot be parsed ({exc})") from None
    except ClientDisconnect:
        # the client left (or its Content-Length promised more than it sent): no one to answer,
        # and nothing wrong with the server, so one line in the log, not a traceback
        log.warning(
            "%s: the client left during the upload (%d of %s bytes received); request dropped",
            _client_name(request),
            received,
            length or "unknown",
        )
        raise HttpError(400, "error: the client disconnected during the upload") from None
    finally:
        reader.close()
    if not reader.ended:
        raise _bad("the multipart form ends early (no closing boundary)", "send the whole form")
    return reader.form


def _client_name(request: Request) -> str:
    """``host:port`` of the request's client, for the log."""
    client = request.client
    return f"{client.host}:{client.port}" if client else "a client"


# ----------------------------------------------------------------------------------------------
# what the page draws


def skeleton_view(bvh: Path, *, fps: float, words: list[tuple[float, float, str]] | None) -> dict:
    """Joint positions per frame of a BVH, for the page to draw lines between.

    Forward kinematics of :mod:`qpg_cli.kinematics` (the renderer's and the metrics'), hip-centric
    as the renderer draws (the root neither moves nor turns: the body faces its rest direction,
    +Z, Y up). Positions are rounded to whole millimetres, int16 little-endian, base64, shape
    (frames, joints, 3): a 24-s take at 60 fps of the 75-joint BEAT skeleton is 0.6 MiB.

    Returns
    -------
    dict
        ``fps``, ``frames``, ``joints`` (names), ``parents``, ``upper_body`` (indices of the
        gesture features' 15 joints), ``positions`` (base64), ``units`` ("mm"), ``words``
        (``[start, end, word]``, seconds).
    """
    from ..bvh import read_bvh
    from ..features import UPPER_BODY_JOINTS, local_rotations
    from ..kinematics import forward_kinematics

    motion = read_bvh(bvh)
    skel = motion.skeleton
    parents = skel.parents
    roots = [j for j, q in enumerate(parents) if q < 0]
    out = np.empty((motion.num_frames, len(parents), 3), dtype="<i2")
    for a in range(0, motion.num_frames, 1024):  # bounded memory at any length
        rot = local_rotations(motion.with_values(motion.values[a : a + 1024]))
        rot[:, roots] = np.eye(3)
        pos = forward_kinematics(
            parents=parents, offsets=skel.offsets, rotations=rot, root_positions=np.zeros(3)
        )
        out[a : a + len(rot)] = np.clip(np.rint(pos * 10.0), -32767, 32767)
    return {
        "fps": fps,  # as asked: the file's Frame Time is rounded to 6 decimals
        "frames": motion.num_frames,
        "joints": skel.names,
        "parents": [int(p) for p in parents],
        "upper_body": [skel.index(n) for n in UPPER_BODY_JOINTS if n in skel.names],
        "positions": base64.b64encode(out.tobytes()).decode("ascii"),
        "units": "mm",
        "words": [[round(a, 4), round(b, 4), w] for a, b, w in words or []],
    }


def _view_words(transcript: Path | None, speech: Path) -> list[tuple[float, float, str]]:
    """The transcript's timed words for the page (plain text is aligned here, for display)."""
    if transcript is None:
        return []
    from ..align import align_transcript
    from ..audio import SAMPLE_RATE, load_audio
    from ..transcript import read_transcript

    words = read_transcript(transcript)
    if not words.timed:
        words, _ = align_transcript(words, load_audio(speech), sr=SAMPLE_RATE)
    return [(w.start, w.end, w.text) for w in words.words]


# ----------------------------------------------------------------------------------------------
# one worker's matcher, thread and queue


class MatchWorker:
    """The matcher of one worker process, with its thread, its queue and its upload folder.

    Parameters
    ----------
    settings : ServeSettings
    """

    def __init__(self, settings: ServeSettings) -> None:
        self.settings = settings
        self.capacity = 1 + settings.queue
        self.ready = False
        self.info: dict | None = None
        self.pending = 0  # admitted requests: running and waiting
        self.running = 0
        self.served = 0
        self._seconds = 1.0  # recent match time (exponential average), for Retry-After
        self._matcher = None
        self._executor: ThreadPoolExecutor | None = None
        self._folder: Path | None = None

    # life ------------------------------------------------------------------------------------
    def start(self) -> None:
        """Open the database, load tables and models (by a warm-up match), make the folder."""
        from ..database import database_summary
        from ..match import Matcher

        t0 = time.perf_counter()
        self._folder = Path(tempfile.mkdtemp(prefix="qpg-serve-"))
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="qpg-match")
        self._matcher = Matcher(self.settings.db)
        self.info = database_summary(self._matcher.database)
        if self.settings.warm_up:
            self._executor.submit(self._warm_up).result()
        self.ready = True
        log.info("worker %d ready in %.1f s", os.getpid(), time.perf_counter() - t0)

    def stop(self) -> None:
        """Finish what is queued, close the database, remove the upload folder."""
        self.ready = False
        if self._executor is not None:
            self._executor.shutdown(wait=True)
        if self._matcher is not None:
            self._matcher.close()
        if self._folder is not None:
            shutil.rmtree(self._folder, ignore_errors=True)

    def _warm_up(self) -> None:
        """Match 2 s of a synthetic voice with a timed word: every table, model and kernel loads."""
        import soundfile as sf

        from ..audio import SAMPLE_RATE

        with self.request_folder() as folder:
            t = np.arange(2 * SAMPLE_RATE) / SAMPLE_RATE
            pitch = 140.0 + 30.0 * np.sin(2 * np.pi * 1.5 * t)
            voice = 0.3 * np.sin(2 * np.pi * np.cumsum(pitch) / SAMPLE_RATE)
            voice *= 0.5 + 0.5 * np.sin(2 * np.pi * 3.0 * t) ** 2
            sf.write(folder / "warm.wav", voice.astype(np.float32), SAMPLE_RATE, subtype="PCM_16")
            (folder / "warm.tsv").write_text("0.2\t0.8\thello\n1.0\t1.6\tworld\n")
            # hybrid: loads the VQ-VAE decoder too (frames, the default, would not need it)
            self._matcher.match(
                folder / "warm.wav",
                folder / "warm.tsv",
                out=folder / "warm.bvh",
                warn=_quiet,
                decode="hybrid",
            )

    @contextlib.contextmanager
    def request_folder(self) -> Iterator[Path]:
        """A fresh private folder inside the worker's, removed on leaving whatever happens."""
        try:
            folder = Path(tempfile.mkdtemp(dir=self._folder))
        except FileNotFoundError:
            # a periodic temp cleaner removed the worker's folder: make a new one, under a new
            # name (the old name, in a shared /tmp, may be someone else's folder by now)
            old, self._folder = self._folder, Path(tempfile.mkdtemp(prefix="qpg-serve-"))
            log.warning("the upload folder %s was removed; uploads now go to %s", old, self._folder)
            folder = Path(tempfile.mkdtemp(dir=self._folder))
        try:
            yield folder
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    # queue -----------------------------------------------------------------------------------
    def admit(self) -> None:
        """Take a place in the queue, or raise 503 with Retry-After when it is full."""
        if not self.ready:
            raise HttpError(
                503, "error: the server is starting (retry shortly)", {"Retry-After": "1"}
            )
        if self.pending >= self.capacity:
            wait = max(1, math.ceil(self._seconds * self.pending))
            raise HttpError(
                503,
                f"error: the server is busy: {self.running} request matching and "
                f"{self.pending - self.running} waiting, the most it holds "
                f"(retry after {wait} s, or run more workers)",
                {"Retry-After": str(wait)},
            )
        self.pending += 1

    def leave(self) -> None:
        self.pending -= 1

    async def run(self, job: Callable[[], Any]) -> Any:
        """Run ``job`` on the match thread, after those queued before it."""
        loop = asyncio.get_running_loop()

        def timed() -> Any:
            self.running += 1
            t0 = time.perf_counter()
            try:
                return job()
            finally:
                self._seconds = 0.7 * self._seconds + 0.3 * (time.perf_counter() - t0)
                self.running -= 1
                self.served += 1

        return await loop.run_in_executor(self._executor, timed)

    # one match -------------------------------------------------------------------------------
    def match(
        self,
        folder: Path,
        form: UploadedForm,
        options: dict[str, Any],
        *,
        trace: bool,
        view: bool,
    ) -> dict:
        """Match an uploaded form (on the match thread); the BVH bytes and what was asked for."""
        shown = {path: name for name, path in form.files.values()}
        speech = form.files["speech"][1]
        transcript = form.files["transcript"][1] if "transcript" in form.files else None
        warnings: list[str] = []
        out = folder / "out.bvh"
        trace_path = folder / "out.json" if trace else None
        try:
            self._matcher.match(
                speech,
                transcript,
                out=out,
                trace=trace_path,
                warn=warnings.append,
                **options,
            )
            result: dict[str, Any] = {"bvh": out.read_bytes(), "warnings": warnings}
            if trace_path is not None:
                result["trace"] = json.loads(trace_path.read_text(encoding="utf-8"))
            if view:
                use_words = transcript if options.get("use_text", True) else None
                words = _view_words(use_words, speech)
                result["view"] = skeleton_view(out, fps=options["fps"], words=words)
        except InputError as exc:  # the request's files
            raise HttpError(400, f"error: {_shown_error(exc, shown, folder)}") from None
        except QpgError as exc:  # the server's own (its database, its folder): not the client's
            log.error("%s", exc)
            raise HttpError(500, f"error: {exc}") from None
        return result


def _quiet(message: str) -> None:
    pass


def _shown_error(exc: QpgError, shown: dict[Path, str], folder: Path) -> str:
    """The error's line with each upload named as it was uploaded, as the CLI names its files."""
    if exc.path is not None and Path(exc.path) in shown:
        exc.path = shown[Path(exc.path)]
    text = str(exc)
    for path, name in shown.items():
        text = text.replace(str(path), name)
    return text.replace(str(folder) + os.sep, "")


# ----------------------------------------------------------------------------------------------
# the application


def _asset(name: str) -> bytes:
    return (resources.files("qpg_cli") / "web" / name).read_bytes()


def _match_body(fps_range: tuple[float, float]) -> dict:
    """The request body of ``POST /v1/match`` as OpenAPI describes it (read as a stream)."""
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
                        "seed": {
                            "type": "integer",
                            "default": 0,
                            "minimum": 0,
                            "maximum": MAX_SEED,
                        },
                        "fps": {
                            "type": "number",
                            "default": 60,
                            "minimum": fps_range[0],
                            "maximum": fps_range[1],
                        },
                        "no_audio": {"type": "boolean", "default": False},
                        "no_text": {"type": "boolean", "default": False},
                        "no_phase": {"type": "boolean", "default": False},
                        "engine": {"type": "string", "enum": list(ENGINES)},
                        "decode": {
                            "type": "string",
                            "enum": list(DECODE_MODES),
                            "default": DEFAULT_DECODE,
                        },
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

    @app.get("/", include_in_schema=False)
    async def page() -> Response:
        return Response(
            _asset("index.html"), media_type=_ASSETS["index.html"], headers=_PAGE_HEADERS
        )

    @app.get("/static/{name}", include_in_schema=False)
    async def static(name: str) -> Response:
        if name not in _ASSETS or name == "index.html":
            raise HttpError(404, f"error: /static/{name}: no such file")
        return Response(_asset(name), media_type=_ASSETS[name], headers=_PAGE_HEADERS)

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
        summary="Gestures for a recording (and its transcript), as BVH.",
        description="A multipart form: the file `speech`, optionally `transcript` (a file or the "
        "text) and the options of `qpg match` named as fields (`no_audio=1`). Returns the BVH as "
        "text/plain, byte-identical to qpg match's for the same inputs and options; with "
        "`?trace=1` and/or `?view=1`, JSON `{bvh, trace, view, warnings}` (`view`: joint "
        "positions per frame for the page). Bad input: 400 with `{error}`, the line qpg match "
        "prints; too large or too long: 413; queue full: 503 with Retry-After.",
        openapi_extra={"requestBody": _match_body(FPS_RANGE)},
        responses={
            200: {"content": {"text/plain": {}, "application/json": {}}},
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
        trace = _flag("trace", query.get("trace", "0"))
        view = _flag("view", query.get("view", "0"))
        worker.admit()
        try:
            with worker.request_folder() as folder:
                form = await receive_form(request, folder, max_bytes=settings.max_bytes)
                options = parse_options(form.fields)  # an unknown field is named first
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
                    lambda: worker.match(folder, form, options, trace=trace, view=view)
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
        headers = {"Content-Disposition": f'inline; filename="{stem}.bvh"'}
        if result["warnings"]:
            headers["X-Qpg-Warnings"] = json.dumps(result["warnings"])
        if not (trace or view):
            return Response(result["bvh"], media_type="text/plain; charset=utf-8", headers=headers)
        body = {"bvh": result["bvh"].decode("utf-8"), "warnings": result["warnings"]}
        for key in ("trace", "view"):
            if key in result:
                body[key] = result[key]
        return JSONResponse(body)

    return app


def app_from_environment() -> FastAPI:
    """The app of a uvicorn worker process, from the settings ``serve`` put in the environment."""
    settings = json.loads(os.environ[SETTINGS_ENV])
    return create_app(
        settings.pop("db"),
        **{k: settings[k] for k in ("max_seconds", "max_upload_mb", "queue", "warm_up")},
    )


# ----------------------------------------------------------------------------------------------
# the server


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
