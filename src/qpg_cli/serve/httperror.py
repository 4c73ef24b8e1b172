"""The answer to a request that cannot be served: a status and one line."""

from __future__ import annotations

from ..errors import QpgError


class HttpError(Exception):
    """A request that cannot be served: status, the one-line message, extra headers."""

    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = " ".join(message.split())
        self.headers = headers or {}


def _bad(message: str, hint: str | None = None) -> HttpError:
    return HttpError(400, f"error: {QpgError(message, hint=hint)}")
