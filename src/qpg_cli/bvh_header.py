"""A BVH file's header and frame count, read without parsing its motion numbers.

Fast on big files: the corpus scan (``qpg inspect``) and the build's checks read every take's
header this way, and only the takes they use are parsed whole (:func:`qpg_cli.bvh.read_bvh`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from .bvh import Skeleton, parse_hierarchy
from .errors import BvhError


@dataclass(frozen=True)
class BvhSummary:
    """What a BVH file holds, without parsing its motion numbers.

    Attributes
    ----------
    skeleton : Skeleton
    frame_time : float
        Seconds per frame (``Frame Time:``).
    frames : int
        Number of non-blank motion lines (the real frame count).
    header_frames : int
        The ``Frames:`` header value, which may disagree with ``frames``.
    """

    skeleton: Skeleton
    frame_time: float
    frames: int
    header_frames: int

    @property
    def duration(self) -> float:
        """``frames * frame_time`` in seconds."""
        return self.frames * self.frame_time


def bvh_summary(path: str | os.PathLike[str]) -> BvhSummary:
    """Read a BVH header and count its motion lines (numbers are not parsed: fast on big files).

    Raises
    ------
    BvhError
        When the file is unreadable, or its header is malformed.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            header: list[str] = []
            for raw in fh:
                line = raw.decode("utf-8")
                if line.strip().upper() == "MOTION":
                    break
                header.append(line)
            else:
                if not header or not header[0].strip().upper().startswith("HIERARCHY"):
                    raise BvhError("does not start with HIERARCHY, so it is not a BVH", path=path)
                raise BvhError("has no MOTION section (truncated?)", path=path)
            if not header or not header[0].strip().upper().startswith("HIERARCHY"):
                raise BvhError("does not start with HIERARCHY, so it is not a BVH", path=path)
            skeleton = parse_hierarchy(header, source=str(path))
            fields: dict[str, str] = {}
            for key in ("frames", "frame time"):
                name, _, value = fh.readline().decode("utf-8").partition(":")
                if name.strip().lower() != key:
                    raise BvhError(f"expected '{key.title()}:' after MOTION", path=path)
                fields[key] = value.strip()
            frames = sum(1 for raw in fh if raw.strip())
    except UnicodeDecodeError:
        raise BvhError("is not a text file, so not a BVH file", path=path) from None
    except OSError as exc:
        raise BvhError(f"cannot be read: {exc.strerror}", path=path) from None
    try:
        header_frames = int(float(fields["frames"]))
        frame_time = float(fields["frame time"])
    except ValueError:
        raise BvhError("Frames or Frame Time is not a number", path=path) from None
    if not frame_time > 0:
        raise BvhError(f"Frame Time must be positive, found {frame_time}", path=path)
    return BvhSummary(skeleton, frame_time, frames, header_frames)
