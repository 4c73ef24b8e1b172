"""BVH motion files: an exact reader and a writer that reproduces the hierarchy.

The reader is generic (any joint count, any channel order, End Sites, tabs or spaces) and trusts
the motion lines, not the ``Frames:`` header, which BEAT files sometimes get wrong: the header value
is kept in :attr:`BvhMotion.header_frames` so callers can warn about a mismatch.

Angles stay in the file's convention: degrees, intrinsic, applied in each joint's declared
channel order (``Xrotation Yrotation Zrotation`` means R = Rx · Ry · Rz).
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TextIO

import numpy as np

from .atomic import atomic_path
from .errors import BvhError

_VALID_CHANNELS = (
    "Xposition",
    "Yposition",
    "Zposition",
    "Xrotation",
    "Yrotation",
    "Zrotation",
)


@dataclass(frozen=True)
class Joint:
    """One joint of a BVH hierarchy.

    Attributes
    ----------
    name : str
    parent : int
        Index of the parent joint in :attr:`Skeleton.joints`, -1 for the root.
    offset : tuple of 3 float
        Offset from the parent, in the file's units (cm for BEAT).
    channels : tuple of str
        Channel names in their declared order, e.g. ``("Xrotation", "Yrotation", "Zrotation")``.
    end_site : tuple of 3 float or None
        Offset of the End Site below this joint, if the file has one.
    """

    name: str
    parent: int
    offset: tuple[float, float, float]
    channels: tuple[str, ...]
    end_site: tuple[float, float, float] | None = None

    @property
    def rotation_order(self) -> str:
        """The rotation axes in declared order, e.g. ``"XYZ"`` ('' if the joint has none)."""
        return "".join(c[0] for c in self.channels if c.endswith("rotation"))


@dataclass(frozen=True)
class Skeleton:
    """A BVH hierarchy: joints in file (depth-first) order."""

    joints: tuple[Joint, ...]

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def parents(self) -> np.ndarray:
        """Parent index per joint, shape (J,), -1 for the root."""
        return np.array([j.parent for j in self.joints], dtype=np.int64)

    @property
    def offsets(self) -> np.ndarray:
        """Joint offsets, shape (J, 3), float64."""
        return np.array([j.offset for j in self.joints], dtype=np.float64)

    @property
    def num_channels(self) -> int:
        return sum(len(j.channels) for j in self.joints)

    def index(self, name: str) -> int:
        """Index of the joint called ``name``; KeyError if absent."""
        for i, j in enumerate(self.joints):
            if j.name == name:
                return i
        raise KeyError(name)

    def channel_columns(self, name: str) -> np.ndarray:
        """Column indices of joint ``name``'s channels in a motion frame, in declared order."""
        start = 0
        for j in self.joints:
            if j.name == name:
                return np.arange(start, start + len(j.channels))
            start += len(j.channels)
        raise KeyError(name)

    def rotation_columns(self, name: str) -> np.ndarray:
        """Column indices of joint ``name``'s rotation channels, in declared order."""
        j = self.joints[self.index(name)]
        cols = self.channel_columns(name)
        return np.array(
            [c for c, ch in zip(cols, j.channels, strict=True) if ch.endswith("rotation")]
        )

    def joints_by_order(self, names: Sequence[str]) -> dict[str, list[int]]:
        """Which of ``names`` (indices into it) have each rotation order, e.g. ``{"ZXY": [0, 2]}``:
        the groups that convert Euler angles one order at a time."""
        groups: dict[str, list[int]] = {}
        for k, name in enumerate(names):
            groups.setdefault(self.joints[self.index(name)].rotation_order, []).append(k)
        return groups

    def bone_offsets(self) -> np.ndarray:
        """Every OFFSET of the hierarchy: each joint's, then each End Site's (in joint order),
        shape (J + end sites, 3), float64."""
        sites = [j.end_site for j in self.joints if j.end_site is not None]
        return np.array([j.offset for j in self.joints] + sites, dtype=np.float64).reshape(-1, 3)

    def with_bone_offsets(self, offsets: np.ndarray) -> Skeleton:
        """This skeleton with the OFFSETs of :meth:`bone_offsets` replaced by ``offsets``."""
        offsets = np.asarray(offsets, dtype=np.float64)
        if offsets.shape != self.bone_offsets().shape:
            raise ValueError(
                f"expected {self.bone_offsets().shape} bone offsets, got {offsets.shape}"
            )
        rows = iter(tuple(float(v) for v in row) for row in offsets)
        joints = [replace(j, offset=next(rows)) for j in self.joints]
        joints = [j if j.end_site is None else replace(j, end_site=next(rows)) for j in joints]
        return Skeleton(tuple(joints))

    def same_topology(self, other: Skeleton) -> bool:
        """True when names, parents and channel lists agree (offsets may differ)."""
        return [(j.name, j.parent, j.channels) for j in self.joints] == [
            (j.name, j.parent, j.channels) for j in other.joints
        ]


@dataclass(frozen=True)
class BvhMotion:
    """A parsed BVH file.

    Attributes
    ----------
    skeleton : Skeleton
    frame_time : float
        Seconds per frame, as written in the file.
    values : np.ndarray, shape (T, C), float32
        One row per motion line; C = ``skeleton.num_channels``, columns in declared order.
    header_frames : int or None
        The ``Frames:`` value of the header (may disagree with T; None for motion built in memory).
    frame_time_text : str or None
        The ``Frame Time:`` value as written, so that rewriting a file keeps it exactly.
    """

    skeleton: Skeleton
    frame_time: float
    values: np.ndarray
    header_frames: int | None = None
    frame_time_text: str | None = field(default=None, compare=False)

    @property
    def num_frames(self) -> int:
        return int(self.values.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def duration(self) -> float:
        return self.num_frames * self.frame_time

    def with_values(self, values: np.ndarray, *, frame_time: float | None = None) -> BvhMotion:
        """A copy with other motion rows (and optionally another frame time)."""
        ft = self.frame_time if frame_time is None else frame_time
        return replace(
            self,
            values=np.asarray(values, dtype=np.float32),
            frame_time=ft,
            header_frames=None,
            frame_time_text=self.frame_time_text if frame_time is None else None,
        )


class _Tokens:
    """Whitespace tokens of the hierarchy part, with line numbers for error messages."""

    def __init__(self, lines: list[str], path: str) -> None:
        self.items: list[tuple[str, int]] = []
        for number, line in enumerate(lines, start=1):
            self.items.extend((tok, number) for tok in line.split())
        self.pos = 0
        self.path = path

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            raise BvhError(f"file ends inside the HIERARCHY while reading {what}", path=self.path)
        tok = self.items[self.pos]
        self.pos += 1
        return tok

    def expect(self, word: str) -> int:
        tok, line = self.next(repr(word))
        if tok.upper() != word.upper():
            raise BvhError(f"line {line}: expected {word!r}, found {tok!r}", path=self.path)
        return line

    def number(self, what: str) -> float:
        tok, line = self.next(what)
        try:
            return float(tok)
        except ValueError:
            raise BvhError(
                f"line {line}: {what} is not a number: {tok!r}", path=self.path
            ) from None


def parse_hierarchy(lines: list[str], *, source: str) -> Skeleton:
    """Parse the HIERARCHY section (``lines`` up to, not including, ``MOTION``).

    ``source`` names the file (or database table) in error messages.
    """
    path = source
    toks = _Tokens(lines, path)
    toks.expect("HIERARCHY")
    joints: list[Joint] = []
    seen: set[str] = set()

    def offset(tokens: _Tokens) -> tuple[float, float, float]:
        tokens.expect("OFFSET")
        return (tokens.number("OFFSET x"), tokens.number("OFFSET y"), tokens.number("OFFSET z"))

    def joint(parent: int) -> None:
        name, line = toks.next("a joint name")
        if name in seen:
            raise BvhError(f"line {line}: joint name {name!r} appears twice", path=path)
        seen.add(name)
        toks.expect("{")
        off = offset(toks)
        toks.expect("CHANNELS")
        n_tok, n_line = toks.next("the channel count")
        try:
            n = int(n_tok)
        except ValueError:
            raise BvhError(
                f"line {n_line}: channel count {n_tok!r} is not an integer", path=path
            ) from None
        if not 0 <= n <= 6:
            raise BvhError(
                f"line {n_line}: joint {name!r} declares {n} channels; BVH allows 0 to 6", path=path
            )
        channels = []
        for _ in range(n):
            ch, ch_line = toks.next("a channel name")
            if ch not in _VALID_CHANNELS:
                raise BvhError(f"line {ch_line}: unknown channel {ch!r}", path=path)
            channels.append(ch)
        index = len(joints)
        joints.append(Joint(name, parent, off, tuple(channels)))
        while True:
            tok, tline = toks.next("JOINT, End Site or '}'")
            word = tok.upper()
            if word == "JOINT":
                joint(index)
            elif word == "END":
                toks.expect("SITE")
                toks.expect("{")
                site = offset(toks)
                toks.expect("}")
                joints[index] = replace(joints[index], end_site=site)
            elif tok == "}":
                return
            else:
                raise BvhError(f"line {tline}: unexpected {tok!r} in joint {name!r}", path=path)

    toks.expect("ROOT")
    joint(-1)
    if toks.pos != len(toks.items):
        tok, line = toks.items[toks.pos]
        raise BvhError(f"line {line}: unexpected {tok!r} after the root joint", path=path)
    return Skeleton(tuple(joints))


def read_bvh(path: str | os.PathLike[str]) -> BvhMotion:
    """Read a BVH file.

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    BvhMotion
        ``values`` has one row per motion line (the ``Frames:`` header is not trusted).

    Raises
    ------
    BvhError
        On any malformed content, naming the file and the line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig", errors="strict")
    except UnicodeDecodeError:
        raise BvhError("is not a text file, so not a BVH file", path=path) from None
    except OSError as exc:
        raise BvhError(f"cannot be read: {exc.strerror}", path=path) from None
    lines = text.splitlines()
    motion_at = next((i for i, ln in enumerate(lines) if ln.strip().upper() == "MOTION"), None)
    if not lines or not lines[0].strip().upper().startswith("HIERARCHY"):
        raise BvhError("does not start with HIERARCHY, so it is not a BVH file", path=path)
    if motion_at is None:
        raise BvhError("has no MOTION section (truncated?)", path=path)
    skeleton = parse_hierarchy(lines[:motion_at], source=str(path))

    header: dict[str, str] = {}
    pos = motion_at + 1
    for key in ("frames", "frame time"):
        if pos >= len(lines) or ":" not in lines[pos]:
            raise BvhError(f"line {pos + 1}: expected '{key.title()}:' (truncated?)", path=path)
        name, _, value = lines[pos].partition(":")
        if name.strip().lower() != key:
            raise BvhError(f"line {pos + 1}: expected '{key.title()}:', found {name!r}", path=path)
        header[key] = value.strip()
        pos += 1
    try:
        header_frames = int(float(header["frames"]))
        frame_time = float(header["frame time"])
    except ValueError:
        raise BvhError(
            f"line {motion_at + 2}: Frames or Frame Time is not a number", path=path
        ) from None
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise BvhError(f"Frame Time must be positive and finite, found {frame_time}", path=path)

    n_ch = skeleton.num_channels
    body = lines[pos:]
    while body and not body[-1].strip():
        body.pop()
    values = np.empty((len(body), n_ch), dtype=np.float32)
    for i, line in enumerate(body):
        parts = line.split()
        if len(parts) != n_ch:
            raise BvhError(
                f"motion line {pos + i + 1} has {len(parts)} values, the hierarchy declares "
                f"{n_ch} channels (truncated or corrupt file?)",
                path=path,
            )
        try:
            row = np.array(parts, dtype=np.float64)
        except ValueError:
            bad = next(p for p in parts if not _is_float(p))
            raise BvhError(
                f"motion line {pos + i + 1}: {bad!r} is not a number", path=path
            ) from None
        if not np.all(np.abs(row) < 3.0e38):  # also catches inf and nan
            raise BvhError(f"motion line {pos + i + 1} holds a non-finite value", path=path)
        values[i] = row
    return BvhMotion(skeleton, frame_time, values, header_frames, header["frame time"])


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _fmt(x: float) -> str:
    return f"{x:.6f}"


def format_hierarchy(skeleton: Skeleton) -> list[str]:
    """The HIERARCHY section as lines (tab-indented, offsets with 6 decimals)."""
    children: dict[int, list[int]] = {i: [] for i in range(len(skeleton.joints))}
    for i, j in enumerate(skeleton.joints):
        if j.parent >= 0:
            children[j.parent].append(i)
    out = ["HIERARCHY"]

    def emit(i: int, depth: int) -> None:
        j = skeleton.joints[i]
        pad = "\t" * depth
        out.append(f"{pad}{'ROOT' if j.parent < 0 else 'JOINT'} {j.name}")
        out.append(f"{pad}{{")
        out.append(f"{pad}\tOFFSET {' '.join(_fmt(v) for v in j.offset)}")
        out.append(f"{pad}\tCHANNELS {len(j.channels)} {' '.join(j.channels)}")
        if j.end_site is not None:
            out.append(f"{pad}\tEnd Site")
            out.append(f"{pad}\t{{")
            out.append(f"{pad}\t\tOFFSET {' '.join(_fmt(v) for v in j.end_site)}")
            out.append(f"{pad}\t}}")
        for c in children[i]:
            emit(c, depth + 1)
        out.append(f"{pad}}}")

    roots = [i for i, j in enumerate(skeleton.joints) if j.parent < 0]
    if len(roots) != 1:
        raise ValueError(f"a BVH skeleton has exactly one root, this one has {len(roots)}")
    emit(roots[0], 0)
    return out


def write_bvh(path: str | os.PathLike[str], motion: BvhMotion, *, decimals: int = 6) -> None:
    """Write ``motion`` to ``path`` atomically (temporary name, then rename).

    The hierarchy is written in joint order with each joint's declared channel order; ``Frames:``
    is the true row count. Values are written with ``decimals`` decimals, so that reading the file
    back gives the same float32 numbers (up to that rounding).
    """
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as fh:
        _write_text(fh, motion, decimals=decimals)


def bvh_bytes(motion: BvhMotion, *, decimals: int = 6) -> bytes:
    """The bytes :func:`write_bvh` writes for ``motion``, without a file (for the service)."""
    buffer = io.StringIO(newline="\n")
    _write_text(buffer, motion, decimals=decimals)
    return buffer.getvalue().encode("utf-8")


def _write_text(fh: TextIO, motion: BvhMotion, *, decimals: int) -> None:
    skel = motion.skeleton
    values = np.asarray(motion.values)
    if values.ndim != 2 or values.shape[1] != skel.num_channels:
        raise ValueError(
            f"motion has shape {values.shape}, skeleton has {skel.num_channels} channels"
        )
    frame_time = motion.frame_time_text or f"{motion.frame_time:.6f}"
    lines = format_hierarchy(skel)
    lines += ["MOTION", f"Frames: {values.shape[0]}", f"Frame Time: {frame_time}"]
    fh.write("\n".join(lines) + "\n")
    if values.shape[0]:
        np.savetxt(fh, values.astype(np.float64), fmt=f"%.{decimals}f", delimiter=" ")
