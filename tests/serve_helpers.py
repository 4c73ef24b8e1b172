"""A real ``qpg serve`` in a subprocess, for the server and browser tests (not a test module)."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

QPG = str(Path(sys.executable).with_name("qpg"))

#: A worker imports torch, librosa and the sentence model and matches a warm-up utterance before
#: it answers; on a busy 2-core machine that has taken 40 s.
START_TIMEOUT = 300.0


class ServerProcess:
    """``qpg serve ARGS --port 0`` started now; :attr:`url` once it is ready.

    Parameters
    ----------
    args : list of str
        Arguments after ``qpg serve`` (``--db`` and others; ``--port 0`` is added).
    env : dict, optional
        Extra environment variables (``TMPDIR`` to watch the upload folder, say).
    """

    def __init__(self, args: list[str], *, env: dict[str, str] | None = None) -> None:
        full_env = {k: v for k, v in os.environ.items() if k != "QPG_DB"}
        full_env.update(env or {})
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            [QPG, "serve", *args, "--port", "0"],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=full_env,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.url = self._wait_ready()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def log(self) -> str:
        return "\n".join(self.lines[-40:])

    def _wait_ready(self) -> str:
        deadline = time.monotonic() + START_TIMEOUT
        url = None
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"qpg serve exited with {self.proc.returncode}:\n{self.log()}")
            if url is None:
                found = [re.search(r"on (http://[\d.]+:\d+)/", line) for line in self.lines]
                url = next((m.group(1) for m in found if m), None)
            if url is not None:
                try:
                    if httpx.get(f"{url}/readyz", timeout=5).status_code == 200:
                        return url
                except httpx.HTTPError:
                    pass  # still loading: the worker accepts connections once it is ready
            time.sleep(0.2)
        self.proc.kill()
        raise RuntimeError(f"qpg serve not ready in {START_TIMEOUT:.0f} s:\n{self.log()}")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 180.0) -> int:
        """Send ``sig`` and wait for the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        return self.wait(timeout)

    def wait(self, timeout: float = 180.0) -> int:
        """The exit status, once the server has stopped (killed after ``timeout`` seconds)."""
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise
        finally:
            self._reader.join(timeout=5)


def partial_upload(url: str, *, body: bytes, length: int) -> socket.socket:
    """A connection to ``url`` that has posted a multipart form's start to ``/v1/match``: the
    headers, with ``Content-Length: length``, and ``body`` (less, say); the caller goes on."""
    host, port = url.rsplit("/", 1)[1].rsplit(":", 1)
    sock = socket.create_connection((host, int(port)), timeout=60)
    sock.sendall(
        b"POST /v1/match HTTP/1.1\r\nHost: %s\r\n"
        b"Content-Type: multipart/form-data; boundary=b\r\nContent-Length: %d\r\n\r\n%s"
        % (host.encode(), length, body)
    )
    return sock
