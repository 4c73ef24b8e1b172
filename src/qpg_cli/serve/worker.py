"""One worker's matcher, with its thread, its queue and its upload folder."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, QpgError
from ..formats import DEFAULT_FORMAT, OutputFormat
from ..options import DecodeMode, MatchOptions
from .form import UploadedForm
from .httperror import HttpError
from .settings import ServeSettings, log
from .view import skeleton_view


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
                out=None,
                options=MatchOptions(decode=DecodeMode.HYBRID),
                warn=_quiet,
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
        options: MatchOptions,
        *,
        fmt: OutputFormat = DEFAULT_FORMAT,
        trace: bool,
        view: bool,
    ) -> dict:
        """Match an uploaded form (on the match thread); the BVH bytes (``bvh``) or, for a
        binary format, the file's bytes (``data``), and what was asked for.

        Nothing is written but the uploads and, for a binary format, the file in ``folder``
        that qpg match writes (read back): the BVH, the trace and the view come from the
        match's result."""
        from ..bvh import bvh_bytes

        shown = {path: name for name, path in form.files.values()}
        speech = form.files["speech"][1]
        transcript = form.files["transcript"][1] if "transcript" in form.files else None
        out = folder / f"match{fmt.suffix}" if fmt.binary else None
        if out is not None:  # an error about the output names what the client asked for
            shown[out] = f"format={fmt.name}"
        warnings: list[str] = []
        try:
            matched = self._matcher.match(
                speech, transcript, out=out, options=options, trace=trace, warn=warnings.append
            )
            result: dict[str, Any] = {"warnings": warnings}
            if out is not None:
                result["data"] = out.read_bytes()
            else:
                result["bvh"] = bvh_bytes(matched.motion)
            if trace:
                result["trace"] = _shown_trace(matched.trace, shown)
            if view:
                result["view"] = skeleton_view(matched.motion, fps=matched.fps, words=matched.words)
        except InputError as exc:  # the request's files
            raise HttpError(400, f"error: {_shown_error(exc, shown, folder)}") from None
        except QpgError as exc:  # the server's own (its database, its folder): not the client's
            log.error("%s", exc)
            raise HttpError(500, f"error: {exc}") from None
        return result


def _quiet(message: str) -> None:
    pass


def _shown_trace(trace: dict, shown: dict[Path, str]) -> dict:
    """The trace with its uploaded option files (``target``) named as they were uploaded."""
    out = dict(trace)
    for name in MatchOptions.path_fields():
        if name in out:
            out[name] = shown.get(Path(out[name]), out[name])
    return out


def _shown_error(exc: QpgError, shown: dict[Path, str], folder: Path) -> str:
    """The error's line with each upload named as it was uploaded, as the CLI names its files."""
    if exc.path is not None and Path(exc.path) in shown:
        exc.path = shown[Path(exc.path)]
    text = str(exc)
    for path, name in shown.items():
        text = text.replace(str(path), name)
    return text.replace(str(folder) + os.sep, "")
