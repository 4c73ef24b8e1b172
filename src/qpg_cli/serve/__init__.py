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

The modules, one topic each: :mod:`.settings` (what a worker is told), :mod:`.httperror` (the
answer to a request that cannot be served), :mod:`.options` (the form's option fields),
:mod:`.form` (the multipart body, streamed), :mod:`.view` (what the page draws),
:mod:`.worker` (the matcher, its thread and queue), :mod:`.app` (the routes), :mod:`.run` (the
server).
"""

from __future__ import annotations

from ..errors import QpgError

try:  # the ``serve`` extra, checked before any module of the package imports from it
    import fastapi  # noqa: F401
    import fastapi_offline  # noqa: F401
    import starlette  # noqa: F401
except ImportError as exc:  # pragma: no cover - only without the extra
    raise QpgError(
        f"qpg serve needs FastAPI and uvicorn ({exc})",
        hint="install the serve extra: pip install 'qpg[serve]' (make install does)",
    ) from None

from .app import create_app
from .run import app_from_environment, serve
from .settings import SETTINGS_ENV

__all__ = ["SETTINGS_ENV", "app_from_environment", "create_app", "serve"]
