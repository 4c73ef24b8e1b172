"""The multipart form of ``POST /v1/match``, streamed: files to the request's folder."""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from fastapi import Request
from starlette.requests import ClientDisconnect

from .httperror import HttpError, _bad
from .options import FILE_FIELDS
from .settings import log

#: Largest text form field (a pasted transcript) kept in memory, bytes.
MAX_FIELD_BYTES = 1 << 20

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

    def __init__(self, folder: Path, file_fields: tuple[str, ...] = FILE_FIELDS) -> None:
        self.folder = folder
        self.file_fields = file_fields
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
        if filename is not None and name in self.file_fields:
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
            if self._name == "transcript" and self._name in self.file_fields:
                if self._buffer.strip():  # an empty text box: no transcript
                    path = self.folder / "transcript"
                    path.write_bytes(bytes(self._buffer))
                    self.form.files["transcript"] = ("transcript", path)
            elif self._name in self.file_fields:
                self._fail(_bad(f"the form field {self._name!r} must be a file, not text"))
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


async def receive_form(
    request: Request,
    folder: Path,
    *,
    max_bytes: int,
    file_fields: tuple[str, ...] = FILE_FIELDS,
    expected: str = "the recording as the file field 'speech'",
) -> UploadedForm:
    """Stream a ``multipart/form-data`` body: file fields into ``folder``, others to memory.

    ``file_fields`` are the fields saved as files (those of ``POST /v1/match`` by default);
    ``expected`` says what the form should hold, for the line refusing a body that is no form.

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
            f"POST multipart/form-data with {expected}",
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
    reader = _FormReader(folder, file_fields)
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
