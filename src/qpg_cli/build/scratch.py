"""The build's scratch folder ``<db>.partial``, its lock ``<db>.lock``, resume and cleanup.

One HDF5 file per finished stage, written under a temporary name and renamed when complete, so
that a build killed at any moment can be resumed from its finished stages (:class:`Scratch`);
:class:`Layers` reads them as one tree. A training saves a checkpoint after every epoch
(``<stage>.checkpoint.h5``), so a resumed build continues from the last finished epoch. The
files are written through :class:`~qpg_cli.h5write.HDF5Writer`, so that a full disk or a file
size limit stops the build with one error, its finished stages and checkpoints kept.
docs/method.md §8.1.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import stat
from pathlib import Path

import h5py

from ..errors import OutputError, QpgError
from ..h5write import HDF5Writer
from ..models.checkpoint import TrainingCheckpoint

#: The build's stages in the order they run; each one's scratch file is ``<stage>.h5``.
STAGES = ("features", "vqvae", "phase", "audio", "text")


class _BuildLock:
    """An exclusive ``flock`` on ``<db>.lock``, held for the whole build.

    A second build of the same database fails at once instead of writing into the first one's
    scratch files (HDF5's own lock is no help: a fresh build replaces the scratch files, which
    gives it new ones to lock). The system releases the lock when its process dies, however it
    dies, so a killed build never blocks the next one. The lock is taken on a file of its own
    because HDF5 takes its own ``flock`` on the files it opens.
    """

    def __init__(self, path: Path, out_path: Path) -> None:
        self.path = path
        for _ in range(100):
            try:
                # O_NOFOLLOW: a link named <db>.lock must not lead the truncate below (and the
                # removal at the end) to someone else's file
                fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o666)
            except OSError as exc:
                raise OutputError(
                    f"cannot create the build's lock file {path.name}: {exc.strerror}",
                    path=out_path,
                    hint="remove it if it is not a build's lock file, or choose another -o",
                ) from None
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                os.close(fd)
                raise OutputError(
                    f"{path.name}, the build's lock file, is not a regular file",
                    path=out_path,
                    hint="remove it, or choose another -o",
                )
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
                os.close(fd)
                raise OutputError(
                    f"another build is writing this database (process {holder} holds "
                    f"{path.name} and works in {out_path.name}.partial)",
                    path=out_path,
                    hint="wait for it to finish, or give another -o",
                ) from None
            except OSError as exc:  # a file system without locks (ENOLCK)
                os.close(fd)
                raise OutputError(
                    f"cannot lock {path.name}: {exc.strerror}", path=out_path
                ) from None
            # A finishing holder removes the file before it lets go: a lock on the removed file
            # would guard nothing, so lock the file that has the name now instead.
            mine = os.fstat(fd)
            with contextlib.suppress(FileNotFoundError):
                named = os.stat(path)
                if (named.st_dev, named.st_ino) == (mine.st_dev, mine.st_ino):
                    break
            os.close(fd)
        else:
            raise OutputError(f"could not take {path.name}: it keeps being replaced", path=out_path)
        self.fd: int | None = fd
        self.ident = (mine.st_dev, mine.st_ino)
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())  # named in the second build's error
        except OSError:  # a full disk: the build cannot start
            self.release()
            raise

    def release(self) -> None:
        """Remove the lock file and let go (in that order: see ``__init__``)."""
        if self.fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        os.close(self.fd)
        self.fd = None


def forget_lock(fd: int, ident: tuple[int, int]) -> None:
    """Close a forked worker's copy of the build lock, so that a worker that outlives a killed
    build cannot keep the next one out (only the fd that is the lock file: with another start
    method the number may be any other file)."""
    with contextlib.suppress(OSError):
        st = os.fstat(fd)
        if (st.st_dev, st.st_ino) == ident:
            os.close(fd)


class Layers:
    """The scratch files as one tree: the stage being written over the finished stages' files.

    Datasets are looked up in the newest file first; groups and datasets are created and deleted
    only in the stage being written (the finished files are open read-only).
    """

    def __init__(self) -> None:
        self.finished: list[h5py.File] = []
        self.current: h5py.File | None = None

    def _files(self) -> list[h5py.File]:
        return ([] if self.current is None else [self.current]) + self.finished[::-1]

    def _writable(self) -> h5py.File:
        if self.current is None:
            raise RuntimeError("no build stage is being written")
        return self.current

    def __getitem__(self, path: str) -> h5py.Dataset | h5py.Group:
        for f in self._files():
            if path in f:
                return f[path]
        raise KeyError(path)

    def __contains__(self, path: str) -> bool:
        return any(path in f for f in self._files())

    def __delitem__(self, path: str) -> None:
        del self._writable()[path]

    def require_group(self, path: str) -> h5py.Group:
        return self._writable().require_group(path)

    def create_group(self, path: str) -> h5py.Group:
        return self._writable().create_group(path)

    def names(self, path: str) -> list[str]:
        """The members of group ``path`` over every file (one stage may add to another's)."""
        return sorted(
            {k for f in self._files() if isinstance(f.get(path), h5py.Group) for k in f[path]}
        )

    def close(self) -> None:
        for f in self._files():
            f.close()
        self.finished, self.current = [], None


#: Work of a stage that an interruption (Ctrl-C) keeps for ``--resume`` to continue: the group
#: of its per-take (or per-block) datasets, and how the kept work is told.
_CONTINUED = {
    "features": ("work/features", "the features of {n} take{s}"),
    "audio": ("work/audio_features", "the audio features of {n} take{s}"),
    "text": ("work/text_vectors", "the text embeddings of {n} block{s} of contexts"),
}
#: The stages that train a model, and the training's name in messages.
_TRAINED = {"vqvae": "VQ-VAE training", "phase": "phase autoencoder training"}
_CONFIG = "config.json"
_SCRATCH_NAMES = re.compile(
    rf"{re.escape(_CONFIG)}(\.tmp)?|({'|'.join(STAGES)})(\.writing|\.unfinished)?\.h5"
    rf"|({'|'.join(_TRAINED)})\.checkpoint\.h5(\.tmp)?"
)


class Scratch:
    """The ``<db>.partial`` scratch folder of a build, and the lock that keeps it to one build.

    The folder holds ``config.json`` (the settings and corpus fingerprint of the build) and one
    HDF5 file per finished stage, ``<stage>.h5``, with all that the stage computed (per-take
    features and codes, models, tables). A stage writes ``<stage>.writing.h5`` and renames it
    when complete; finished files are only read. A build killed at any moment therefore leaves
    its finished stages intact, and the next run drops the half-written file (the metadata of an
    HDF5 file open for writing when its process is killed can point past its end, and then the
    file does not open). A features, audio or text stage stopped by Ctrl-C is closed cleanly as
    ``<stage>.unfinished.h5``, and ``--resume`` continues it from its last take (or block). The
    trainings of the vqvae and phase stages keep ``<stage>.checkpoint.h5`` (:meth:`checkpoint`),
    replaced after every epoch, so that ``--resume`` continues them from their last finished
    epoch after a Ctrl-C, a kill or a failed write (full disk, file size limit).
    """

    def __init__(self, out_path: Path, config: dict, *, resume: bool) -> None:
        self.path = out_path.with_name(out_path.name + ".partial")
        self.lock = _BuildLock(out_path.with_name(out_path.name + ".lock"), out_path)
        self.h5 = Layers()
        self.stage: str | None = None
        self._writer: HDF5Writer | None = None  # the stage's file, while it is written
        self.finished: list[str] = []
        try:
            self._open(json.dumps(config, sort_keys=True), resume)
        except BaseException:
            self.h5.close()
            self.lock.release()
            raise

    def _open(self, config: str, resume: bool) -> None:
        folder = self.path
        if resume and folder.is_file():
            raise QpgError(
                "cannot resume: it is the scratch file of an older qpg, which this one cannot use",
                path=folder,
                hint="run again without --resume to start over",
            )
        saved = None
        if resume:
            with contextlib.suppress(OSError):  # no folder, or one killed before its config
                saved = (folder / _CONFIG).read_text(encoding="utf-8")
        if saved is not None and saved != config:
            raise QpgError(
                "cannot resume: the unfinished build used other settings or corpus files",
                path=folder,
                hint="run again without --resume to start over",
            )
        if saved is None:
            self._remove()
            folder.mkdir()
            tmp = folder / f"{_CONFIG}.tmp"
            try:
                tmp.write_text(config, encoding="utf-8")
                os.replace(tmp, folder / _CONFIG)
            except BaseException:  # a full disk: the new folder goes, with what it holds
                self._remove()
                raise
        for name in os.listdir(folder):
            # a killed writer's file cannot be trusted (the checkpoints' temporaries likewise)
            if name.endswith((".writing.h5", ".h5.tmp")):
                (folder / name).unlink()
        for stage in STAGES:  # stages run in order: each one's file needs the ones before
            path = folder / f"{stage}.h5"
            if not path.exists():
                break
            try:
                self.h5.finished.append(h5py.File(path, "r"))
            except OSError as exc:
                raise QpgError(
                    f"cannot resume: {path.name} does not open ({exc})",
                    path=folder,
                    hint="run again without --resume to start over",
                ) from None
            self.finished.append(stage)

    def _remove(self) -> None:
        """Remove the scratch folder, or what else has its name (an older qpg's scratch file);
        never a folder with files that no build writes."""
        path = self.path
        if not path.is_dir() or path.is_symlink():
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            return
        names = sorted(os.listdir(path))
        foreign = [n for n in names if not _SCRATCH_NAMES.fullmatch(n)]
        if foreign:
            raise OutputError(
                f"is the name of the build's scratch folder, but holds files no build writes "
                f"({', '.join(foreign[:3])})",
                path=path,
                hint="move them away, or give another -o",
            )
        for name in names:
            (path / name).unlink()
        path.rmdir()

    def checkpoint(self, stage: str) -> TrainingCheckpoint:
        """The training checkpoint of ``stage`` (one of the stages that train a model)."""
        if stage not in _TRAINED:
            raise ValueError(f"stage {stage!r} trains no model")
        return TrainingCheckpoint(self.path / f"{stage}.checkpoint.h5")

    def done(self, stage: str) -> bool:
        """Whether ``stage`` finished in this or an earlier (resumed) run."""
        return stage in self.finished

    def begin(self, stage: str) -> None:
        """Open ``stage``'s file for writing (continuing an interrupted one's work)."""
        writing = self.path / f"{stage}.writing.h5"
        unfinished = self.path / f"{stage}.unfinished.h5"
        if unfinished.exists():
            os.replace(unfinished, writing)
            self._writer = HDF5Writer(writing, mode="r+")
        else:
            self._writer = HDF5Writer(writing)
        self.h5.current = self._writer.file
        self.stage = stage

    @property
    def writing(self) -> Path | None:
        """The file of the stage being written, if one is."""
        return None if self.stage is None else self.path / f"{self.stage}.writing.h5"

    def write_failure(self) -> OSError | None:
        """The write to the stage's file that failed (full disk, file size limit), if one did."""
        return None if self._writer is None else self._writer.failure

    def check_writes(self) -> None:
        """Raise :meth:`write_failure`, if any: the build stops at its next safe point, not at
        the end of the stage."""
        if self._writer is not None:
            self._writer.check()

    def finish(self) -> None:
        """Make the stage being written a finished one: close, sync, rename, reopen read-only."""
        stage, writer = self.stage, self._writer
        assert stage is not None and writer is not None
        writer.close()
        writer.check()  # until the rename, a failure leaves the stage's file to abort()
        writing, done = self.path / f"{stage}.writing.h5", self.path / f"{stage}.h5"
        fd = os.open(writing, os.O_RDONLY)
        try:  # on disk before the name says finished: a lost machine leaves no empty stage
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(writing, done)
        self.h5.current, self.stage, self._writer = None, None, None
        self.h5.finished.append(h5py.File(done, "r"))
        self.finished.append(stage)
        if stage in _TRAINED:  # its model is in the stage's file now
            self.checkpoint(stage).remove()

    def abort(self, *, interrupted: bool, write_failed: bool = False) -> str | None:
        """After a failed or interrupted run: keep what ``--resume`` can use, remove the rest.

        Returns what was kept (for the error message), or None when nothing was and the folder
        is gone. An interruption keeps a stage's per-take work and the training checkpoints; a
        failed write (``write_failed``: full disk, file size limit) keeps the checkpoints, whose
        files are whole (the one being written is a temporary); the stage's file is dropped when
        one of its writes failed. After another error (a broken take, a diverged training), the
        corpus or the settings must change, and with them the configuration that ``--resume``
        checks: only the finished stages are kept.
        """
        stage, current, writer = self.stage, self.h5.current, self._writer
        partial = 0
        kept_work = ""
        if current is not None and writer is not None:
            group, told = _CONTINUED.get(stage or "", ("", ""))
            if interrupted and writer.failure is None and group and group in current:
                partial = len(current[group])
                kept_work = told.format(n=partial, s="s" * (partial > 1))
            self.h5.current, self.stage, self._writer = None, None, None
            writer.close()
            writing = self.path / f"{stage}.writing.h5"
            if partial:
                os.replace(writing, self.path / f"{stage}.unfinished.h5")
            else:
                writing.unlink(missing_ok=True)
        self.h5.close()
        trainings = []
        for trained, name in _TRAINED.items():
            checkpoint = self.checkpoint(trained) if self.path.is_dir() else None
            if checkpoint is None:
                continue
            progress = checkpoint.progress() if interrupted or write_failed else None
            if progress is None:
                checkpoint.remove()
            else:
                trainings.append(f"the {name} up to epoch {progress[0]} of {progress[1]}")
        kept = []
        if self.finished:
            kept.append(
                f"the finished stage{'s' * (len(self.finished) > 1)} " + ", ".join(self.finished)
            )
        if kept_work:
            kept.append(kept_work)
        kept += trainings
        try:
            if not kept:
                self._remove()
        finally:
            self.lock.release()
        return " and ".join(kept) or None

    def remove(self) -> None:
        """After a successful build: remove the scratch folder and let the next build in."""
        try:
            self.h5.close()
            self._remove()
        finally:
            self.lock.release()
