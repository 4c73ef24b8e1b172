"""The training windows of the build's models, cut batch by batch from the scratch features.

The features stage leaves every take's (T, 135) float32 features in its finished scratch file.
The VQ-VAE and the phase autoencoder train on windows of them, normalised (and, for the VQ-VAE,
mirrored): cutting those per batch from the file, instead of holding every take (and a mirrored
copy of each) in memory, keeps the build's memory independent of the hours of motion. Reads are
positioned reads of the file (``os.pread`` at each dataset's offset), not a memory map, so the
pages read stay in the system's file cache and do not count as the build's resident memory.

Every window holds exactly the values the whole-take computation gave (the same float32
subtraction, division and sign flips, element by element), so the trained models do not depend
on how the windows are cut. On a GPU the batches are prepared one epoch's plan ahead in a
background thread, in pinned memory, so the GPU does not wait for the disk.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Sequence

import h5py
import numpy as np
import torch

from ..constants import UPPER_BODY_JOINTS
from ..features import mirror_features

__all__ = ["FeatureReader", "PhaseWindows", "VQWindows"]


class FeatureReader:
    """Rows of the per-take feature datasets of finished (read-only) scratch files.

    Parameters
    ----------
    datasets : sequence of h5py.Dataset
        One (T_i, D) float32 dataset per take, all of one width D. A contiguous, uncompressed
        dataset (what the features stage writes) is read with ``os.pread``; any other through
        h5py.
    """

    def __init__(self, datasets: Sequence[h5py.Dataset]) -> None:
        self._fds: dict[str, int] = {}
        self._where: list[tuple[int | None, int]] = []
        self._datasets = list(datasets)
        self.lengths = [int(ds.shape[0]) for ds in self._datasets]
        widths = {int(ds.shape[1]) for ds in self._datasets}
        if len(widths) > 1:
            raise ValueError(f"feature widths differ: {sorted(widths)}")
        self.width = widths.pop() if widths else 0
        self.dtype = np.dtype(np.float32)
        for ds in self._datasets:
            offset = ds.id.get_offset()
            plain = ds.chunks is None and ds.compression is None and ds.dtype == self.dtype
            if offset is None or not plain:
                self._where.append((None, 0))
                continue
            name = ds.file.filename
            if name not in self._fds:
                self._fds[name] = os.open(name, os.O_RDONLY)
            self._where.append((self._fds[name], int(offset)))

    def read_into(self, take: int, start: int, out: np.ndarray) -> None:
        """Frames ``start:start + len(out)`` of take ``take`` into ``out``, a C-contiguous
        (n, D) float32 array (read straight into it)."""
        fd, offset = self._where[take]
        n = len(out)
        if fd is None:
            out[...] = self._datasets[take][start : start + n]
            return
        row = self.width * self.dtype.itemsize
        got = os.preadv(fd, [memoryview(out).cast("B")], offset + start * row)
        if got != n * row:
            raise OSError(f"short read of take {take}'s features: {got} of {n * row} bytes")

    def close(self) -> None:
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()


class _Planned:
    """Normalised windows of a :class:`FeatureReader`'s takes, in batches prepared ahead, in the
    order of an epoch's plan, by one background thread.

    ``plan(batches)`` (called by :func:`~qpg_cli.models.training.fit_epochs` at each epoch's
    start) starts the thread when ``ahead`` is on; a request for the plan's next batch takes it
    from the queue, any other request is computed on the spot. Either way the values are the
    same: preparing a batch is a pure function of its indices. A subclass lists its windows in
    ``index``, one row each.
    """

    index: np.ndarray

    def __len__(self) -> int:
        return len(self.index)

    def __init__(
        self, reader: FeatureReader, *, mean: np.ndarray, std: np.ndarray, ahead: bool, pin: bool
    ) -> None:
        self.reader = reader
        self.mean = np.asarray(mean, dtype=np.float32)
        self.std = np.asarray(std, dtype=np.float32)
        self.ahead = ahead
        self.pin = pin
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._queue: queue.Queue = queue.Queue(maxsize=4)
        self._expected: list[np.ndarray] = []

    def _make(self, rows: np.ndarray) -> torch.Tensor:
        raise NotImplementedError

    def _output(self, shape: tuple[int, ...]) -> tuple[torch.Tensor, np.ndarray]:
        tensor = torch.empty(shape, dtype=torch.float32, pin_memory=self.pin)
        return tensor, tensor.numpy()

    def plan(self, batches: list[np.ndarray]) -> None:
        self.close()
        if not self.ahead:
            return
        self._stop = threading.Event()
        self._queue = queue.Queue(maxsize=4)
        self._expected = [np.asarray(b) for b in batches]
        self._thread = threading.Thread(
            target=self._produce, args=(list(self._expected), self._stop, self._queue), daemon=True
        )
        self._thread.start()

    def _produce(self, batches: list[np.ndarray], stop: threading.Event, out: queue.Queue) -> None:
        for rows in batches:
            try:
                item: object = self._make(rows)
            except BaseException as exc:  # handed to the training thread, which raises it
                item = exc
            while not stop.is_set():
                try:
                    out.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if stop.is_set() or isinstance(item, BaseException):
                return

    def _take(self, rows: np.ndarray) -> torch.Tensor:
        if self._thread is not None and self._expected and np.array_equal(self._expected[0], rows):
            self._expected.pop(0)
            item = self._queue.get()
            if isinstance(item, BaseException):
                raise item
            return item
        return self._make(np.asarray(rows))

    def close(self) -> None:
        """Stop the background thread, if any."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
        self._expected = []


class VQWindows(_Planned):
    """The VQ-VAE's normalised (T, D) windows of the training takes, cut when indexed.

    Windows start at frames ``0, stride, 2·stride, …`` of each take while they fit (as
    :func:`~qpg_cli.models.vqvae.make_windows` cuts them), takes in the given order; with
    ``mirror`` the same windows of every take's left/right mirror follow (as if the mirrored
    takes were appended). Indexing with an integer array or a slice gives a stacked
    (n, length, D) float32 array; ``len``, ``shape`` and ``ndim`` are those of that array of
    every window.

    Parameters
    ----------
    reader : FeatureReader
    takes : sequence of int
        Takes of ``reader`` to cut from; takes shorter than ``length`` give none.
    mean, std : np.ndarray, shape (D,), float32
        Normalisation statistics.
    length, stride : int
    mirror, compat_euler : bool
        Append mirrored windows (:func:`~qpg_cli.features.mirror_features`).
    joints : sequence of str
        The features' joints, whose left and right the mirror swaps (default BEAT's 15).
    ahead, pin : bool
        Prepare planned batches in a background thread; in pinned memory (for a GPU).
    """

    def __init__(
        self,
        reader: FeatureReader,
        takes: Sequence[int],
        *,
        mean: np.ndarray,
        std: np.ndarray,
        length: int,
        stride: int,
        mirror: bool = False,
        compat_euler: bool = False,
        joints: Sequence[str] = UPPER_BODY_JOINTS,
        ahead: bool = False,
        pin: bool = False,
    ) -> None:
        super().__init__(reader, mean=mean, std=std, ahead=ahead, pin=pin)
        self.length = length
        # the mirror as a column permutation and signs (read off mirror_features itself): one
        # gather and one product per batch, each value still the same one value times ±1
        probe = mirror_features(
            np.arange(1, reader.width + 1, dtype=np.float32)[None],
            compat_euler=compat_euler,
            joints=joints,
        )[0]
        self._mirror_columns = (np.abs(probe) - 1).astype(np.int64)
        self._signs = np.sign(probe).astype(np.float32)
        rows = []
        for mirrored in (False, True) if mirror else (False,):
            for take in takes:
                starts = np.arange(0, reader.lengths[take] - length + 1, stride, dtype=np.int64)
                rows.append(
                    np.stack([np.full_like(starts, take), starts, starts * 0 + mirrored], 1)
                )
        self.index = np.concatenate(rows) if rows else np.zeros((0, 3), dtype=np.int64)
        self.shape = (len(self.index), length, reader.width)
        self.ndim = 3

    def _make(self, rows: np.ndarray) -> torch.Tensor:
        picked = self.index[rows]
        tensor, out = self._output((len(picked), self.length, self.reader.width))
        for k, (take, start, _) in enumerate(picked):
            self.reader.read_into(int(take), int(start), out[k])
        mirrored = picked[:, 2].astype(bool)
        if mirrored.any():  # mirror the raw features, then normalise (as for whole takes)
            out[mirrored] = np.take(out[mirrored], self._mirror_columns, axis=2) * self._signs
        np.subtract(out, self.mean, out=out)
        np.divide(out, self.std, out=out)
        return tensor

    def __getitem__(self, rows: np.ndarray | slice) -> np.ndarray:
        if isinstance(rows, slice):
            rows = np.arange(len(self))[rows]
        return self._take(np.asarray(rows)).numpy()


class PhaseWindows(_Planned):
    """The phase autoencoder's velocity windows, centred on every ``stride``-th frame of the
    takes, cut per batch (as :func:`~qpg_cli.models.pae.velocity_windows` cuts them: the
    normalised motion's velocity ``x_t - x_{t-1}``, 0 for a take's first frame and outside it).

    The window source :func:`~qpg_cli.models.pae.train_pae` accepts: ``len``, ``channels`` and
    ``batch(rows)`` giving a (B, D, window) float32 tensor.
    """

    def __init__(
        self,
        reader: FeatureReader,
        takes: Sequence[int],
        *,
        mean: np.ndarray,
        std: np.ndarray,
        window: int,
        stride: int,
        ahead: bool = False,
        pin: bool = False,
    ) -> None:
        super().__init__(reader, mean=mean, std=std, ahead=ahead, pin=pin)
        self.window = window
        self.channels = reader.width
        rows = []
        for take in takes:
            centres = np.arange(0, reader.lengths[take], stride, dtype=np.int64)
            rows.append(np.stack([np.full_like(centres, take), centres], 1))
        self.index = np.concatenate(rows) if rows else np.zeros((0, 2), dtype=np.int64)

    def _make(self, rows: np.ndarray) -> torch.Tensor:
        picked = self.index[rows]
        w = self.window
        tensor, out = self._output((len(picked), self.channels, w))
        velocity = np.zeros((w, self.channels), dtype=np.float32)
        frames = np.empty((w + 1, self.channels), dtype=np.float32)
        for k, (take, centre) in enumerate(picked):
            n = self.reader.lengths[int(take)]
            lo = int(centre) - w // 2  # the window's first frame
            first, stop = max(lo, 1), min(lo + w, n)  # frames with a velocity in the window
            velocity[:] = 0.0
            if stop > first:
                x = frames[: stop - first + 1]  # frames first - 1 .. stop - 1
                self.reader.read_into(int(take), first - 1, x)
                np.subtract(x, self.mean, out=x)
                np.divide(x, self.std, out=x)
                np.subtract(x[1:], x[:-1], out=velocity[first - lo : stop - lo])
            out[k] = velocity.T
        return tensor

    def batch(self, rows: np.ndarray) -> torch.Tensor:
        return self._take(np.asarray(rows))
