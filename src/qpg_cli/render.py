"""Preview renders: gestures as a stick-figure video with the speech, a GIF, or a contact sheet.

Every file of a render becomes one panel holding a front view and a side view of the whole
skeleton, computed by forward kinematics (:mod:`qpg_cli.kinematics`) and drawn hip-centric, as the
gesture features see it: the root's translation and rotation are removed, so the body faces the
skeleton's rest direction (+Z in BEAT, Y up, its right towards -X). The front view looks at the
character's face (its right hand on the viewer's left), the side view looks from its right (it
faces the viewer's right). The 15 upper-body joints of the gesture features are drawn strong
(right side red, left side blue), the head as a circle, everything else (fingers, legs) thin.

Timing: video frame ``i`` shows time ``i / fps``; each motion is sampled at that time by linear
interpolation of its joint positions, so audio and video never drift apart, whatever the motion's
own frame rate. A motion shorter than the render (a shorter ``--compare`` file, or speech longer
than the motion) holds its last pose, and the caller is told through ``log``.

Drawing uses matplotlib's Agg canvas with one figure per render: the static parts (titles, time
line, word spans, waveform) are drawn once and restored per frame, only the stick figures and
the cursor are redrawn every frame, and texts only when they change. Frames are piped to the
ffmpeg binary of ``imageio-ffmpeg`` (H.264, yuv420p, AAC speech in the same command, a fixed
thread count so that the same inputs give the same bytes). Every output goes through
:mod:`qpg_cli.atomic`: an error or interruption never leaves a partial file.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import numbers
import os
import subprocess
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import atomic_path, check_writable
from .bvh import BvhMotion, read_bvh
from .errors import BvhError, InputError, OutputError, QpgError
from .features import UPPER_BODY_JOINTS, local_rotations, motion_fps
from .kinematics import end_site_positions, forward_kinematics, forward_kinematics_rotations
from .outputs import check_outputs

#: Default video frame size (width, height) in pixels.
VIDEO_SIZE = (960, 540)
#: Default contact-sheet size (width, height) in pixels.
SHEET_SIZE = (1600, 900)
#: Smallest and largest accepted frame sizes.
MIN_SIZE = (160, 90)
MAX_SIZE = (7680, 4320)
#: Accepted video frame rates.
FPS_RANGE = (1.0, 120.0)

VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov")
GIF_SUFFIX = ".gif"

# Colours: strong right / left / trunk, and the thin bones of the same sides.
_RIGHT = "#c8364b"
_LEFT = "#2a66b0"
_TRUNK = "#25272c"
_THIN_RIGHT = "#e3a3ac"
_THIN_LEFT = "#9fbde2"
_THIN = "#a3a7ad"
_CURSOR = "#e4572e"
_MUTED = "#6b6f76"
_WORD_FILL = ("#dfe6ee", "#ccd6e2")

# Frames per forward-kinematics batch: bounds the memory of long clips (rotations are 72 B each).
_FK_CHUNK = 4096
# x264 output depends on its thread count; a fixed count keeps renders byte-identical everywhere.
_X264_THREADS = 2
# GIF frame delays are whole centiseconds and players slow down delays under 2 cs.
_GIF_MAX_FPS = 50.0
# Frames sampled to build the GIF palette (the palette is made before the frames are streamed).
_GIF_PALETTE_FRAMES = 12
# Words around the cursor that the caption shows, in seconds before the current time.
_CAPTION_BACK = 2.5

LogFn = Callable[[str], None]


@dataclass(frozen=True)
class RenderReport:
    """What :func:`render_video` wrote.

    Attributes
    ----------
    path : Path
        The video or GIF.
    frames : int
        Video frames written; frame ``i`` shows time ``i / fps``.
    fps : float
    duration : float
        ``frames / fps`` seconds: the longest input (motion or speech), rounded up to a frame.
    size : tuple of int
        (width, height) in pixels.
    padding : tuple of (str, float)
        (label, seconds) for every motion that holds its last pose at the end because it is
        shorter than the longest input (only those padded by at least half a frame).
    audio_duration : float or None
        Length of the speech in seconds (the audio stream's length), None without audio.
    gif : bool
        Whether an animated GIF (no audio) was written instead of an MP4.
    """

    path: Path
    frames: int
    fps: float
    duration: float
    size: tuple[int, int]
    padding: tuple[tuple[str, float], ...]
    audio_duration: float | None
    gif: bool


# ----------------------------------------------------------------------------------------------
# pure math


def parse_size(text: str) -> tuple[int, int]:
    """Parse a frame size written ``WIDTHxHEIGHT``.

    Parameters
    ----------
    text : str
        e.g. ``"960x540"`` (``X`` and surrounding spaces accepted).

    Returns
    -------
    tuple of int
        (width, height) in pixels.

    Raises
    ------
    InputError
        When the text is not two positive integers joined by ``x``, or the size lies outside
        :data:`MIN_SIZE` .. :data:`MAX_SIZE`.
    """
    parts = str(text).strip().lower().split("x")
    hint = "write the size as WIDTHxHEIGHT, e.g. 960x540"
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise InputError(f"size {text!r} is not WIDTHxHEIGHT", hint=hint)
    size = (int(parts[0]), int(parts[1]))
    _size_check(size)
    return size


def _size_check(size: Sequence[int]) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise InputError(f"size {size!r} is not a (width, height) pair") from None
    if (w, h) != tuple(size):
        raise InputError(f"size {size!r} must be whole pixels")
    if not (MIN_SIZE[0] <= w <= MAX_SIZE[0] and MIN_SIZE[1] <= h <= MAX_SIZE[1]):
        raise InputError(
            f"size {w}x{h} is outside {MIN_SIZE[0]}x{MIN_SIZE[1]} .. {MAX_SIZE[0]}x{MAX_SIZE[1]}",
            hint="choose e.g. 960x540",
        )
    return w, h


def frame_count(duration: float, *, fps: float) -> int:
    """Video frames needed to show ``duration`` seconds: one at each ``i / fps < duration``.

    Parameters
    ----------
    duration : float
        Seconds (> 0).
    fps : float
        Video frame rate.

    Returns
    -------
    int
        ``ceil(duration * fps)`` (at least 1); the tolerance absorbs rounding, so 3 s at 30 fps is
        90 frames, not 91.
    """
    if not (duration > 0 and fps > 0):
        raise ValueError(f"duration and fps must be positive, got {duration} and {fps}")
    return max(1, math.ceil(duration * fps - 1e-6))


def positions_at(positions: np.ndarray, *, src_fps: float, times: np.ndarray) -> np.ndarray:
    """Sample motion at given times by linear interpolation between its frames.

    Parameters
    ----------
    positions : np.ndarray, shape (T, P, 3)
        Points per source frame; frame ``k`` is at time ``k / src_fps``.
    src_fps : float
        Source frame rate.
    times : np.ndarray, shape (N,)
        Seconds. Times after the last frame hold the last pose (padding), times before 0 the first.

    Returns
    -------
    np.ndarray, shape (N, P, 3), same dtype as ``positions``
    """
    pos = np.asarray(positions)
    if pos.ndim != 3 or pos.shape[0] == 0:
        raise ValueError(f"positions must have shape (T>0, P, 3), got {pos.shape}")
    last = pos.shape[0] - 1
    # Multiply before dividing so that integer ratios (120 -> 30 fps) land exactly on frames.
    u = np.clip(np.asarray(times, dtype=np.float64) * src_fps, 0.0, float(last))
    i0 = np.floor(u).astype(np.int64)
    i1 = np.minimum(i0 + 1, last)
    w = (u - i0).astype(pos.dtype)[:, None, None]
    return pos[i0] + w * (pos[i1] - pos[i0])


def wrist_speed(positions: np.ndarray, *, fps: float) -> np.ndarray:
    """Speed of points over time by central differences.

    Parameters
    ----------
    positions : np.ndarray, shape (T, K, 3)
        e.g. the two wrists, in cm.
    fps : float
        Frame rate of ``positions``.

    Returns
    -------
    np.ndarray, shape (T, K), float64
        Speed in units per second (cm/s); zeros for a single frame.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.shape[0] < 2:
        return np.zeros(pos.shape[:2])
    return np.linalg.norm(np.gradient(pos, axis=0), axis=-1) * fps


def key_pose_frames(speed: np.ndarray, *, poses: int) -> np.ndarray:
    """Pick key poses: the stillest moment of each of ``poses`` equal parts of the clip.

    A gesture's key pose is where the hands stop (the end of a stroke, a hold): each part shows
    the frame of its lowest local minimum of the summed hand speed, or its middle frame when the
    hands never slow down in it (a minimum at a part's edge is no pause, only a cut).

    Parameters
    ----------
    speed : np.ndarray, shape (T,) or (T, K)
        Speed per frame (summed over K points when 2-D).
    poses : int
        Number of parts (at most T are returned).

    Returns
    -------
    np.ndarray, shape (min(poses, T),), int64
        Increasing frame indices.
    """
    s = np.asarray(speed, dtype=np.float64)
    if s.ndim == 2:
        s = s.sum(axis=1)
    n = s.shape[0]
    if n == 0 or poses < 1:
        raise ValueError(f"need at least one frame and one pose, got {n} and {poses}")
    k = min(poses, n)
    valley = np.zeros(n, dtype=bool)
    valley[1:-1] = (s[1:-1] <= s[:-2]) & (s[1:-1] < s[2:])
    edges = np.linspace(0, n, k + 1).round().astype(np.int64)
    picks = []
    for a, b in itertools.pairwise(edges):
        cand = a + np.nonzero(valley[a:b])[0]
        picks.append(int(cand[np.argmin(s[cand])]) if cand.size else int((a + b - 1) // 2))
    return np.array(picks, dtype=np.int64)


def audio_envelope(samples: np.ndarray, *, sr: int, duration: float, bins: int) -> np.ndarray:
    """Peak amplitude of a signal in ``bins`` equal time bins over ``[0, duration)``.

    Parameters
    ----------
    samples : np.ndarray, shape (N,)
    sr : int
        Sample rate.
    duration : float
        Seconds covered by the bins (bins after the signal's end are 0).
    bins : int

    Returns
    -------
    np.ndarray, shape (bins,), float64
        Normalised so that the loudest bin is 1 (all zeros for silence).
    """
    y = np.abs(np.asarray(samples, dtype=np.float64))
    edges = np.minimum((np.arange(bins + 1) * (duration * sr / bins)).astype(np.int64), y.size)
    env = np.zeros(bins)
    for b in range(bins):
        if edges[b + 1] > edges[b]:
            env[b] = y[edges[b] : edges[b + 1]].max()
    peak = env.max()
    return env / peak if peak > 0 else env


# ----------------------------------------------------------------------------------------------
# skeleton -> stick figure


@dataclass(frozen=True)
class _Stick:
    """One motion as a stick figure: points per frame and the polylines joining them."""

    label: str
    path: Path
    positions: np.ndarray  # (T, P, 3) float32: joints, then End Sites
    fps: float
    # Drawing order of (colour, strong, point indices): chains of points with -1 between chains.
    groups: tuple[tuple[str, bool, np.ndarray], ...]
    names: tuple[str, ...]  # (P,) joint names; End Sites as "<joint>/end"
    # The head as a circle from the Head joint (skull base) to its farthest descendant (crown).
    head: tuple[int, int] | None
    head_size: float  # circle diameter, in the motion's units

    @property
    def duration(self) -> float:
        return self.positions.shape[0] / self.fps

    def point(self, name: str) -> int:
        return self.names.index(name)


def _side(name: str) -> int:
    """-1 for the character's right, +1 for its left, 0 for the middle."""
    if name.startswith("Right"):
        return -1
    if name.startswith("Left"):
        return 1
    return 0


def _skeleton_points(motion: BvhMotion) -> np.ndarray:
    """Hip-centric world positions of every joint and End Site, shape (T, J + E, 3), float32."""
    skel = motion.skeleton
    parents = skel.parents
    offsets = skel.offsets
    roots = [j for j, q in enumerate(parents) if q < 0]
    site_parents = np.array([j for j, jt in enumerate(skel.joints) if jt.end_site is not None])
    site_offsets = np.array([jt.end_site for jt in skel.joints if jt.end_site is not None])
    n_frames = motion.num_frames
    out = np.empty((n_frames, len(parents) + len(site_parents), 3), dtype=np.float32)
    for a in range(0, n_frames, _FK_CHUNK):
        part = motion.with_values(motion.values[a : a + _FK_CHUNK])
        rot = local_rotations(part)
        # Hip-centric: the root neither moves nor turns, so the body faces its rest direction.
        rot[:, roots] = np.eye(3)
        pos = forward_kinematics(
            parents=parents, offsets=offsets, rotations=rot, root_positions=np.zeros(3)
        )
        out[a : a + len(rot), : len(parents)] = pos
        if len(site_parents):
            glob = forward_kinematics_rotations(parents=parents, rotations=rot)
            out[a : a + len(rot), len(parents) :] = end_site_positions(
                positions=pos,
                global_rotations=glob,
                site_parents=site_parents,
                site_offsets=site_offsets,
            )
    return out


def _chains(bones: list[tuple[int, int]]) -> np.ndarray:
    """Point indices of polylines through ``bones`` (depth-first order), -1 between polylines.

    A bone that starts where the previous one ended continues its polyline, so that arms and
    the spine are drawn with round joins instead of overlapping caps.
    """
    idx: list[int] = []
    for parent, child in bones:
        if not idx or idx[-1] != parent:
            if idx:
                idx.append(-1)
            idx.append(parent)
        idx.append(child)
    return np.array(idx, dtype=np.int64)


def _stick_build(motion: BvhMotion, *, label: str, path: Path) -> _Stick:
    skel = motion.skeleton
    names = list(skel.names)
    n_joints = len(names)
    point_parents = [int(q) for q in skel.parents]
    for j, jt in enumerate(skel.joints):
        if jt.end_site is not None:
            names.append(f"{jt.name}/end")
            point_parents.append(j)
    positions = _skeleton_points(motion)

    def ancestors(point: int) -> Iterator[int]:
        while point_parents[point] >= 0:
            point = point_parents[point]
            yield point

    # Bones below Head (HeadEnd and its End Site in BEAT) are replaced by the head circle.
    head = None
    head_size = 0.0
    if "Head" in names:
        h = names.index("Head")
        skull = [q for q in range(len(names)) if h in ancestors(q)]
        if skull:
            dist = np.linalg.norm(positions[0, skull] - positions[0, h], axis=-1)
            head, head_size = (h, skull[int(np.argmax(dist))]), float(dist.max())
    upper = set(UPPER_BODY_JOINTS)
    by_style: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for child, parent in enumerate(point_parents):
        if parent < 0 or (head is not None and head[0] in ancestors(child)):
            continue
        strong = child < n_joints and names[child] in upper
        side = _side(names[child] if child < n_joints else names[parent])
        by_style.setdefault((int(strong), side), []).append((parent, child))
    colors = {
        (1, -1): _RIGHT,
        (1, 1): _LEFT,
        (1, 0): _TRUNK,
        (0, -1): _THIN_RIGHT,
        (0, 1): _THIN_LEFT,
        (0, 0): _THIN,
    }
    # Thin first, then left, trunk, right: seen from its right, the right arm is the nearest.
    order = [(0, 0), (0, 1), (0, -1), (1, 1), (1, 0), (1, -1)]
    groups = tuple(
        (colors[key], bool(key[0]), _chains(_dfs_sorted(by_style[key], n_joints)))
        for key in order
        if key in by_style
    )
    return _Stick(
        label=label,
        path=path,
        positions=positions,
        fps=motion_fps(motion),
        groups=groups,
        names=tuple(names),
        head=head,
        head_size=head_size,
    )


def _dfs_sorted(bones: list[tuple[int, int]], n_joints: int) -> list[tuple[int, int]]:
    """Bones in depth-first order of their child (End Sites right after their joint)."""

    def key(bone: tuple[int, int]) -> tuple[int, int]:
        parent, child = bone
        return (child, 0) if child < n_joints else (parent, 1)

    return sorted(bones, key=key)


def _motion_load(path: Path, *, log: LogFn) -> BvhMotion:
    if not path.exists():
        raise BvhError("does not exist", path=path, hint="check the BVH file name")
    if path.is_dir():
        raise BvhError("is a folder, expected a BVH file", path=path)
    motion = read_bvh(path)
    if motion.num_frames == 0:
        raise BvhError("has no motion frames, so there is nothing to render", path=path)
    if motion.header_frames is not None and motion.header_frames != motion.num_frames:
        log(
            f"{path}: the header says {motion.header_frames} frames but the file holds "
            f"{motion.num_frames}; rendering the {motion.num_frames} frames"
        )
    return motion


# Horizontal (front: X, side: Z) and vertical (Y) axes of the two views.
_VIEWS = (("front", 0), ("side", 2))


def _view_box(stick: _Stick, axis: int) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) of a view over every frame."""
    pts = stick.positions
    return (
        float(pts[..., axis].min()),
        float(pts[..., axis].max()),
        float(pts[..., 1].min()),
        float(pts[..., 1].max()),
    )


def _limits(
    box: tuple[float, float, float, float], *, scale: float, w_px: float, h_px: float
) -> tuple[tuple[float, float], tuple[float, float]]:
    cx, cy = (box[0] + box[1]) / 2, (box[2] + box[3]) / 2
    hw, hh = scale * w_px / 2, scale * h_px / 2
    return (cx - hw, cx + hw), (cy - hh, cy + hh)


def _scale_common(
    boxes: list[tuple[float, float, float, float]], w_px: float, h_px: float
) -> float:
    """cm per pixel that fits every box (with a margin); the same for every view and panel."""
    need = max(max((b[1] - b[0]) / w_px, (b[3] - b[2]) / h_px) for b in boxes)
    return max(need, 1e-3) * 1.12


def _words_clean(words: Any, *, log: LogFn) -> list[tuple[float, float, str]]:
    """(start, end, text) from Words, triples or a Transcript; untimed words are dropped."""
    words = getattr(words, "words", words)  # a whole Transcript
    if not words:
        return []
    out: list[tuple[float, float, str]] = []
    untimed = 0
    for n, w in enumerate(words, start=1):
        try:
            if hasattr(w, "start"):
                start, end, text = float(w.start), float(w.end), str(w.text)
            else:
                start, end, text = float(w[0]), float(w[1]), str(w[2])
        except (TypeError, ValueError, IndexError):
            raise InputError(f"word {n} is not (start, end, text): {w!r}") from None
        if not (math.isfinite(start) and math.isfinite(end)):
            untimed += 1
            continue
        if end < start or start < 0:
            raise InputError(f"word {n} ({text!r}) has an invalid span {start:.3f}-{end:.3f} s")
        if text.strip():
            out.append((start, end, text.strip()))
    if untimed:
        log(f"{untimed} word(s) without times are not drawn (align the transcript first)")
    out.sort(key=lambda w: w[0])
    return out


def _labels_make(paths: Sequence[Path], labels: Sequence[str] | None) -> list[str]:
    if labels is not None:
        labels = [str(x) for x in labels]
        if len(labels) != len(paths):
            raise InputError(f"{len(labels)} label(s) given for {len(paths)} motion file(s)")
        return labels
    names = [p.name for p in paths]
    if len(set(names)) < len(names):  # same file name in different folders
        names = [str(Path(p.parent.name) / p.name) for p in paths]
    return names


def _mpl() -> tuple[Any, Any]:
    """matplotlib's Figure and Agg canvas (an optional dependency: qpg[render])."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise QpgError(
            "rendering needs matplotlib, which is not installed",
            hint="pip install 'qpg[render]'",
        ) from None
    return Figure, FigureCanvasAgg


def _ffmpeg_exe() -> str:
    try:
        import imageio_ffmpeg
    except ImportError:
        raise QpgError(
            "video rendering needs imageio-ffmpeg, which is not installed",
            hint="pip install 'qpg[render]'",
        ) from None
    return imageio_ffmpeg.get_ffmpeg_exe()


# ----------------------------------------------------------------------------------------------
# drawing


def _fig_rect(fig_w: float, fig_h: float, x: float, y: float, w: float, h: float) -> list[float]:
    """Figure-fraction rectangle of a pixel box whose top-left corner is (x, y)."""
    return [x / fig_w, 1 - (y + h) / fig_h, w / fig_w, h / fig_h]


def _view_axes(fig: Any, rect: list[float]) -> Any:
    ax = fig.add_axes(rect)
    ax.set_axis_off()
    return ax


def _stick_lines(
    ax: Any, stick: _Stick, *, width_px: float, scale: float, animated: bool
) -> list[Any]:
    """Line2D artists of ``stick`` added to ``ax``: one per drawing group, then the head.

    ``scale`` is the view's units per pixel (it sizes the head circle); the data is set by
    :func:`_lines_set`.
    """
    from matplotlib.lines import Line2D

    lines = []
    for color, strong, _ in stick.groups:
        width = width_px if strong else max(0.6, width_px * 0.32)
        line = Line2D(
            [],
            [],
            color=color,
            linewidth=_pt(width),
            solid_capstyle="round",
            solid_joinstyle="round",
            animated=animated,
        )
        ax.add_line(line)
        lines.append(line)
    if stick.head is not None:
        head = Line2D(
            [],
            [],
            linestyle="none",
            marker="o",
            markersize=_pt(stick.head_size / scale),
            markerfacecolor="none",
            markeredgecolor=_TRUNK,
            markeredgewidth=_pt(width_px * 0.8),
            animated=animated,
        )
        ax.add_line(head)
        lines.append(head)
    return lines


def _lines_set(lines: list[Any], stick: _Stick, pose: np.ndarray, axis: int) -> None:
    """Put one pose (P, 3) into the lines of a view whose horizontal axis is ``axis``."""
    for line, (_, _, idx) in zip(lines, stick.groups, strict=False):
        pts = pose[idx].astype(np.float64)
        pts[idx < 0] = np.nan  # NaN breaks the polyline between chains
        line.set_data(pts[:, axis], pts[:, 1])
    if stick.head is not None:
        centre = (pose[stick.head[0]].astype(np.float64) + pose[stick.head[1]]) / 2
        lines[-1].set_data([centre[axis]], [centre[1]])


def _pt(px: float) -> float:
    return px * 72 / 100


class _TextCache:
    """Texts in a band of the figure that change rarely: drawn once per distinct content.

    Drawing text is the slowest part of a frame; the band's pixels are copied after drawing and
    restored while the texts stay the same. The band must hold nothing else that is animated.
    """

    def __init__(self, canvas: Any, texts: list[Any], bbox: Any) -> None:
        self.canvas = canvas
        self.texts = texts
        self.bbox = bbox
        self.key: tuple[str, ...] | None = None
        self.region: Any = None

    def draw(self, values: tuple[str, ...]) -> None:
        if values == self.key and self.region is not None:
            self.canvas.restore_region(self.region)
            return
        for text, value in zip(self.texts, values, strict=True):
            text.set_text(value)
            if value:
                text.figure.draw_artist(text)
        self.key = values
        self.region = self.canvas.copy_from_bbox(self.bbox)


class _VideoCanvas:
    """One reused matplotlib figure; :meth:`frame` draws the figures for one instant."""

    def __init__(
        self,
        sticks: list[_Stick],
        *,
        size: tuple[int, int],
        duration: float,
        title: str,
        words: list[tuple[float, float, str]],
        envelope: np.ndarray | None,
    ) -> None:
        from matplotlib.patches import Rectangle
        from matplotlib.transforms import Bbox

        figure_cls, canvas_cls = _mpl()
        w, h = size
        self.sticks = sticks
        self.duration = duration
        self.words = words
        self.word_starts = np.array([s for s, _, _ in words])
        fig = figure_cls(figsize=(w / 100, h / 100), dpi=100, facecolor="white")
        self.canvas = canvas_cls(fig)
        self.fig = fig
        u = h / 540  # font and line sizes follow the frame height

        title_h = max(14.0, 40 * u)
        track_h = max(18.0, (70 if (words or envelope is not None) else 34) * u)
        caption_h = max(10.0, 34 * u) if words else 0.0
        margin = max(4.0, 14 * u)
        fs_title = _pt(max(7.0, 19 * u))
        fs_small = _pt(max(5.0, 12 * u))
        fs_caption = _pt(max(6.0, 17 * u))

        def text(x_px: float, y_px: float, value: str, **kw: Any) -> Any:
            """A figure text at pixel (x, y) from the top-left corner."""
            return fig.text(x_px / w, 1 - y_px / h, value, parse_math=False, **kw)

        text(
            margin,
            title_h / 2,
            title,
            ha="left",
            va="center",
            fontsize=fs_title,
            fontweight="bold",
            color=_TRUNK,
        )
        clock = text(
            w - margin,
            title_h / 2,
            "",
            ha="right",
            va="center",
            fontsize=fs_small * 1.1,
            color=_MUTED,
            family="monospace",
            animated=True,
        )
        self.clock = _TextCache(
            self.canvas, [clock], Bbox.from_extents(w * 0.62, h - title_h, w, h)
        )

        # Panels: a grid of at most 3 columns, each split into a front and a side view (the
        # front view is wider: it has to hold the arm span).
        n = len(sticks)
        ncols = min(n, 3)
        nrows = math.ceil(n / ncols)
        area_h = h - title_h - track_h - caption_h - margin
        cell_w = (w - margin) / ncols
        cell_h = area_h / nrows
        label_h = max(10.0, 26 * u) if n > 1 else 0.0
        view_caption_h = max(8.0, 18 * u)
        view_ws = ((cell_w - margin) * 0.56, (cell_w - margin) * 0.44)
        view_h = cell_h - label_h - view_caption_h
        if min(view_ws) < 8 or view_h < 8:
            raise InputError(
                f"size {w}x{h} is too small for {n} panel(s)", hint="give a larger size"
            )
        boxes = [_view_box(s, axis) for s in sticks for _, axis in _VIEWS]
        widths = [view_ws[v] for _ in sticks for v in range(len(_VIEWS))]
        scale = max(_scale_common([b], vw, view_h) for b, vw in zip(boxes, widths, strict=True))
        stroke = float(np.clip(view_h / 110, 1.2, 7.0))
        self.views: list[tuple[Any, list[Any], int, int]] = []  # (axes, lines, stick, axis)
        for k, stick in enumerate(sticks):
            row, col = divmod(k, ncols)
            x0 = margin + col * cell_w
            y0 = title_h + row * cell_h
            if label_h:
                text(
                    x0 + (cell_w - margin) / 2,
                    y0 + label_h / 2,
                    stick.label,
                    ha="center",
                    va="center",
                    fontsize=fs_small * 1.15,
                    fontweight="bold",
                    color=_TRUNK,
                )
            vx = x0
            for v, (view_name, axis) in enumerate(_VIEWS):
                vw, vy = view_ws[v], y0 + label_h
                ax = _view_axes(fig, _fig_rect(w, h, vx, vy, vw, view_h))
                xlim, ylim = _limits(_view_box(stick, axis), scale=scale, w_px=vw, h_px=view_h)
                ax.set_xlim(*xlim)
                ax.set_ylim(*ylim)
                lines = _stick_lines(ax, stick, width_px=stroke, scale=scale, animated=True)
                self.views.append((ax, lines, k, axis))
                caption = "front" if view_name == "front" else "side (from its right)"
                text(
                    vx + vw / 2,
                    vy + view_h + view_caption_h / 2,
                    caption,
                    ha="center",
                    va="center",
                    fontsize=fs_small,
                    color=_MUTED,
                )
                vx += vw

        # Caption of the words being spoken, just above the time line: the words of the last
        # seconds in grey, the current one in bold, both anchored at the centre.
        self.caption = None
        if words:
            cy = h - track_h - margin * 0.5 - caption_h / 2
            prev = text(
                w / 2 - 3 * u,
                cy,
                "",
                ha="right",
                va="center",
                fontsize=fs_caption,
                color=_MUTED,
                animated=True,
            )
            now = text(
                w / 2 + 3 * u,
                cy,
                "",
                ha="left",
                va="center",
                fontsize=fs_caption,
                fontweight="bold",
                color=_TRUNK,
                animated=True,
            )
            band = Bbox.from_extents(0, h - cy - caption_h / 2, w, h - cy + caption_h / 2)
            self.caption = _TextCache(self.canvas, [prev, now], band)

        # Time line: waveform, word spans, a moving cursor and the current word highlighted.
        tick_h = max(8.0, 16 * u)
        tl_x, tl_w = margin * 2, w - margin * 4
        tl_y, tl_h = h - track_h - margin * 0.3, track_h - tick_h
        tl = fig.add_axes(_fig_rect(w, h, tl_x, tl_y, tl_w, max(tl_h, 4.0)))
        tl.set_xlim(0, duration)
        tl.set_ylim(0, 1)
        tl.set_facecolor("#f3f4f6")
        tl.set_yticks([])
        for side in ("top", "right", "left"):
            tl.spines[side].set_visible(False)
        tl.spines["bottom"].set_color("#c2c6cc")
        tl.tick_params(axis="x", labelsize=fs_small * 0.9, colors=_MUTED, length=2 * u + 1, pad=1)
        word_band = (0.58, 0.97)
        if envelope is not None:
            lo, hi = (0.03, 0.55) if words else (0.05, 0.95)
            mid, half = (lo + hi) / 2, (hi - lo) / 2
            t = (np.arange(envelope.size) + 0.5) * duration / envelope.size
            tl.fill_between(t, mid - half * envelope, mid + half * envelope, color="#9aa3ae", lw=0)
        px_per_s = tl_w / duration
        fs_word = fs_small * 0.95
        char_px = fs_word * 100 / 72 * 0.6  # a generous average glyph width
        for n_word, (start, end, value) in enumerate(words):
            tl.add_patch(
                Rectangle(
                    (start, word_band[0]),
                    end - start,
                    word_band[1] - word_band[0],
                    color=_WORD_FILL[n_word % 2],
                    lw=0,
                )
            )
            if (end - start) * px_per_s > len(value) * char_px + 2:  # label only where it fits
                tl.text(
                    (start + end) / 2,
                    sum(word_band) / 2,
                    value,
                    ha="center",
                    va="center",
                    fontsize=fs_word,
                    color=_TRUNK,
                    clip_on=True,
                    parse_math=False,
                )
        self.highlight = Rectangle(
            (0, word_band[0]),
            0,
            word_band[1] - word_band[0],
            color=_CURSOR,
            alpha=0.35,
            lw=0,
            animated=True,
        )
        tl.add_patch(self.highlight)
        self.cursor = tl.axvline(0, color=_CURSOR, lw=_pt(max(1.0, 2 * u)), animated=True)
        self.timeline = tl

        self.canvas.draw()
        self.background = self.canvas.copy_from_bbox(fig.bbox)

    def _caption(self, t: float) -> tuple[tuple[str, str], int]:
        """(earlier words, current word) at ``t`` and the current word's index (-1: none)."""
        i = int(np.searchsorted(self.word_starts, t, side="right")) - 1
        current = i if i >= 0 and t < self.words[i][1] else -1
        j = i if current < 0 else i - 1
        prev: list[str] = []
        while j >= 0 and self.words[j][1] > t - _CAPTION_BACK and len(prev) < 8:
            prev.append(self.words[j][2])
            j -= 1
        now = self.words[current][2] if current >= 0 else ""
        return (" ".join(reversed(prev)), now), current

    def frame(self, t: float, poses: Sequence[np.ndarray]) -> np.ndarray:
        """Draw the instant ``t`` (seconds) with one pose (P, 3) per stick.

        Returns
        -------
        np.ndarray, shape (H, W, 4), uint8
            RGBA view of the canvas, valid until the next call.
        """
        self.canvas.restore_region(self.background)
        # Cached text bands first: restoring them must not cover this frame's figures.
        self.clock.draw((f"{t:5.1f} / {self.duration:.1f} s",))
        current = -1
        if self.caption is not None:
            texts, current = self._caption(t)
            self.caption.draw(texts)
        for ax, lines, k, axis in self.views:
            _lines_set(lines, self.sticks[k], poses[k], axis)
            for line in lines:
                ax.draw_artist(line)
        if current >= 0:
            start, end, _ = self.words[current]
            self.highlight.set_x(start)
            self.highlight.set_width(end - start)
            self.timeline.draw_artist(self.highlight)
        self.cursor.set_xdata([t, t])
        self.timeline.draw_artist(self.cursor)
        return np.asarray(self.canvas.buffer_rgba())


# ----------------------------------------------------------------------------------------------
# ffmpeg


@contextlib.contextmanager
def _ffmpeg(args: list[str], *, out: Path, what: str) -> Iterator[Any]:
    """Run ffmpeg reading raw frames on stdin; yield a ``write(frame)`` function.

    Raises OutputError with ffmpeg's last message when it fails. The process never outlives the
    block (it is killed on errors and interrupts).
    """
    exe = _ffmpeg_exe()
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            [exe, "-hide_banner", "-loglevel", "error", "-y", *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=err,
        )

        def fail() -> OutputError:
            proc.wait()
            err.seek(0)
            lines = err.read().decode("utf-8", "replace").strip().splitlines()
            reason = lines[-1] if lines else f"exit status {proc.returncode}"
            return OutputError(f"ffmpeg could not write the {what}: {reason}", path=out)

        def write(frame: np.ndarray) -> None:
            try:
                proc.stdin.write(memoryview(np.ascontiguousarray(frame)).cast("B"))  # type: ignore[union-attr]
            except OSError:  # BrokenPipeError: ffmpeg has stopped
                raise fail() from None

        try:
            yield write
            with contextlib.suppress(OSError):
                proc.stdin.close()  # type: ignore[union-attr]
            if proc.wait() != 0:
                raise fail()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            with contextlib.suppress(OSError):
                proc.stdin.close()  # type: ignore[union-attr]


def _raw_input(size: tuple[int, int], fps: float) -> list[str]:
    rate = Fraction(fps).limit_denominator(1001)
    return [
        "-f", "rawvideo", "-pix_fmt", "rgba", "-s", f"{size[0]}x{size[1]}",
        "-framerate", f"{rate.numerator}/{rate.denominator}", "-i", "pipe:0",
    ]  # fmt: skip


def _mp4_args(size: tuple[int, int], fps: float, audio: Path | None, tmp: Path) -> list[str]:
    args = _raw_input(size, fps)
    if audio is not None:
        args += ["-i", str(audio)]
    args += ["-map", "0:v:0"]
    if audio is not None:
        args += ["-map", "1:a:0", "-c:a", "aac", "-b:a", "96k"]
    args += [
        # Convert with, and tag, BT.709 so that players show the drawn colours.
        "-vf", "scale=out_color_matrix=bt709:out_range=tv,setparams=color_primaries=bt709:"
        "color_trc=bt709:colorspace=bt709:range=tv,format=yuv420p",
        "-c:v", "libx264", "-preset", "fast", "-crf", "20", "-tune", "animation",
        "-pix_fmt", "yuv420p", "-threads", str(_X264_THREADS),
        "-map_metadata", "-1", "-fflags", "+bitexact", "-flags:v", "+bitexact",
        "-flags:a", "+bitexact", "-movflags", "+faststart", "-f", "mp4", str(tmp),
    ]  # fmt: skip
    return args


def _palette_args(size: tuple[int, int], fps: float, palette: Path) -> list[str]:
    return [
        *_raw_input(size, fps),
        "-vf", "palettegen=stats_mode=full", "-frames:v", "1", "-update", "1",
        "-f", "image2", str(palette),
    ]  # fmt: skip


def _gif_args(size: tuple[int, int], fps: float, palette: Path, tmp: Path) -> list[str]:
    return [
        *_raw_input(size, fps), "-i", str(palette),
        "-lavfi", "[0:v][1:v]paletteuse=dither=bayer:bayer_scale=4",
        "-loop", "0", "-f", "gif", str(tmp),
    ]  # fmt: skip


# ----------------------------------------------------------------------------------------------
# public API


def _noop(_: str) -> None:
    pass


def _output_check(out: Path, *, gif: bool, inputs: Sequence[Path]) -> bool:
    """Validate the output name (before any work) and return whether it is a GIF."""
    if out.is_dir():
        check_writable(out)  # raises: is a folder
    suffix = out.suffix.lower()
    if suffix == GIF_SUFFIX:
        gif = True
    if gif and suffix != GIF_SUFFIX:
        raise OutputError("an animated GIF must be named .gif", path=out)
    if not gif and suffix not in VIDEO_SUFFIXES:
        raise OutputError(
            f"the video is written as MP4, so its name must end in {', '.join(VIDEO_SUFFIXES)}",
            path=out,
            hint="name it .mp4, or .gif for an animated GIF",
        )
    check_outputs([out], inputs)  # not an input (links and .. included), not a device
    check_writable(out)
    return gif


def render_video(
    motion_paths: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    *,
    audio: str | os.PathLike[str] | None = None,
    labels: Sequence[str] | None = None,
    words: Sequence[Any] | None = None,
    fps: float = 30,
    size: tuple[int, int] = VIDEO_SIZE,
    gif: bool = False,
    title: str | None = None,
    log: LogFn | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> RenderReport:
    """Render motions as a stick-figure video with the speech, or as an animated GIF.

    Parameters
    ----------
    motion_paths : sequence of path
        BVH files; the first is the main one, the others are compared with it. Each becomes a
        panel (front and side view), all in sync.
    out : path
        ``.mp4`` (also ``.m4v``/``.mov``: MP4 data) or ``.gif``.
    audio : path, optional
        Speech to mux (AAC) and to draw as a waveform on the time line; any format
        :func:`qpg_cli.audio.load_audio` decodes. Not muxed into a GIF.
    labels : sequence of str, optional
        One panel label per motion (default: the file names).
    words : sequence, optional
        :class:`qpg_cli.transcript.Word` objects or ``(start, end, text)`` triples (seconds),
        drawn on the time line and as a caption; words without times are skipped (logged).
    fps : float
        Video frame rate; frame ``i`` shows time ``i / fps``.
    size : tuple of int
        (width, height) in pixels; both even for MP4 (H.264 with yuv420p).
    gif : bool
        Write an animated GIF (also implied by a ``.gif`` name).
    title : str, optional
        Title line (default: the main file's name).
    log : callable, optional
        Called with one line per notable event (padding, no audio in a GIF, ...).
    progress : callable, optional
        Called as ``progress(done, total)`` after each video frame (e.g. to drive a progress bar).

    Returns
    -------
    RenderReport

    Raises
    ------
    InputError
        Bad size or fps, labels that do not match the files, words with invalid spans.
    BvhError
        A motion file that is missing, not a BVH or has no frames.
    AudioError
        Audio that is missing or cannot be decoded.
    OutputError
        An output that cannot be written (checked before rendering) or an ffmpeg failure; no
        partial file is left either way.
    """
    say = log or _noop
    paths = [Path(p) for p in motion_paths]
    if not paths:
        raise InputError("no motion file to render", hint="give at least one BVH file")
    out = Path(out)
    w, h = _size_check(size)
    if not (isinstance(fps, numbers.Real) and FPS_RANGE[0] <= fps <= FPS_RANGE[1]):
        raise InputError(f"fps {fps!r} is outside {FPS_RANGE[0]:g}..{FPS_RANGE[1]:g}")
    fps = float(fps)
    audio_path = None if audio is None else Path(audio)
    inputs = paths + ([audio_path] if audio_path is not None else [])
    gif = _output_check(out, gif=gif, inputs=inputs)
    if not gif and (w % 2 or h % 2):
        raise InputError(
            f"size {w}x{h}: H.264 video needs an even width and height",
            hint=f"use {w + w % 2}x{h + h % 2}",
        )
    label_list = _labels_make(paths, labels)
    word_list = _words_clean(words, log=say)
    _ffmpeg_exe()
    _mpl()

    sticks = [
        _stick_build(_motion_load(p, log=say), label=lab, path=p)
        for p, lab in zip(paths, label_list, strict=True)
    ]
    samples, sr = None, None
    if audio_path is not None:
        from .audio import audio_info, load_audio

        sr = audio_info(audio_path).sample_rate
        samples = load_audio(audio_path, sr=sr)
    audio_duration = None if samples is None or sr is None else samples.size / sr

    longest_motion = max(s.duration for s in sticks)
    content = max(longest_motion, audio_duration or 0.0)
    n_frames = frame_count(content, fps=fps)
    duration = n_frames / fps
    # Padding is measured against the longest input, not the render rounded up to whole frames.
    padding = []
    for stick in sticks:
        pad = content - stick.duration
        if pad >= 0.5 / fps:
            padding.append((stick.label, pad))
            say(
                f"{stick.label} lasts {stick.duration:.2f} s, the render {content:.2f} s: "
                f"its last pose is held for {pad:.2f} s"
            )
    if audio_duration is not None and audio_duration < longest_motion - 0.5 / fps:
        say(f"the speech ({audio_duration:.2f} s) ends before the motion ({longest_motion:.2f} s)")
    if gif and audio_path is not None:
        say("a GIF has no sound: the speech is only drawn on the time line")
    if gif and fps > _GIF_MAX_FPS:
        say(f"GIF players slow down frame rates above {_GIF_MAX_FPS:g} fps; consider fps=30")

    envelope = None
    if samples is not None and sr is not None:
        envelope = audio_envelope(samples, sr=sr, duration=duration, bins=max(16, w // 2))
    drawer = _VideoCanvas(
        sticks,
        size=(w, h),
        duration=duration,
        title=title if title is not None else paths[0].name,
        words=word_list,
        envelope=envelope,
    )

    def frame(i: int) -> np.ndarray:
        t = i / fps
        times = np.array([t])
        poses = [positions_at(s.positions, src_fps=s.fps, times=times)[0] for s in sticks]
        return drawer.frame(t, poses)

    with tempfile.TemporaryDirectory(prefix="qpg-render-") as work, atomic_path(out) as tmp:
        work_dir = Path(work)
        if gif:
            # The palette must exist before the frames stream by: build it from a few of them.
            palette = work_dir / "palette.png"
            picks = np.linspace(0, n_frames - 1, _GIF_PALETTE_FRAMES).round().astype(int)
            with _ffmpeg(_palette_args((w, h), fps, palette), out=out, what="GIF palette") as write:
                for i in np.unique(picks):
                    write(frame(int(i)))
            args = _gif_args((w, h), fps, palette, tmp)
            what = "GIF"
        else:
            audio_tmp = None
            if samples is not None and sr is not None:
                import soundfile as sf

                audio_tmp = work_dir / "speech.wav"
                sf.write(str(audio_tmp), samples, sr, subtype="FLOAT")
            args = _mp4_args((w, h), fps, audio_tmp, tmp)
            what = "video"
        with _ffmpeg(args, out=out, what=what) as write:
            for i in range(n_frames):
                write(frame(i))
                if progress is not None:
                    progress(i + 1, n_frames)
    return RenderReport(
        path=out,
        frames=n_frames,
        fps=fps,
        duration=duration,
        size=(w, h),
        padding=tuple(padding),
        audio_duration=audio_duration,
        gif=gif,
    )


def render_sheet(
    motion_path: str | os.PathLike[str],
    out_png: str | os.PathLike[str],
    *,
    poses: int = 8,
    size: tuple[int, int] = SHEET_SIZE,
    words: Sequence[Any] | None = None,
    title: str | None = None,
    log: LogFn | None = None,
) -> Path:
    """Render a contact sheet: key poses across the clip over a plot of the hands' speed.

    The clip is cut into ``poses`` equal parts and each part shows its stillest frame (lowest
    summed wrist speed: where a gesture holds), in a front view at one common scale. Below, the
    speed of both wrists (``RightHand``, ``LeftHand``; cm/s) over time, with each key pose marked
    and the words, when given, along the top.

    Parameters
    ----------
    motion_path : path
        A BVH file with ``RightHand`` and ``LeftHand`` joints.
    out_png : path
        ``.png`` file.
    poses : int
        Number of key poses, 1 to 32 (fewer when the clip has fewer frames).
    size : tuple of int
        (width, height) in pixels.
    words : sequence, optional
        :class:`qpg_cli.transcript.Word` objects or ``(start, end, text)`` triples.
    title : str, optional
        Title line (default: the file's name).
    log : callable, optional
        Called with one line per notable event.

    Returns
    -------
    Path
        ``out_png``.

    Raises
    ------
    InputError, BvhError, OutputError
        Bad size or pose count, an unusable BVH (also one without wrists), an unwritable output.
    """
    say = log or _noop
    path = Path(motion_path)
    out = Path(out_png)
    w, h = _size_check(size)
    if not (isinstance(poses, numbers.Integral) and 1 <= poses <= 32):
        raise InputError(f"poses {poses!r} must be a whole number from 1 to 32")
    if out.is_dir():
        check_writable(out)  # raises: is a folder
    if out.suffix.lower() != ".png":
        raise OutputError("a contact sheet is a PNG image: name it .png", path=out)
    check_outputs([out], [path])  # not the input (links and .. included), not a device
    check_writable(out)
    word_list = _words_clean(words, log=say)
    figure_cls, canvas_cls = _mpl()

    stick = _stick_build(_motion_load(path, log=say), label=path.name, path=path)
    try:
        wrists = [stick.point("RightHand"), stick.point("LeftHand")]
    except ValueError:
        raise BvhError(
            "has no RightHand/LeftHand joints, so the hand speed cannot be plotted",
            path=path,
            hint="use a BEAT-style skeleton",
        ) from None
    speed = wrist_speed(stick.positions[:, wrists], fps=stick.fps)
    picks = key_pose_frames(speed, poses=poses)
    if len(picks) < poses:
        say(f"{path.name} has only {len(picks)} frame(s): showing {len(picks)} pose(s)")
    times = np.arange(stick.positions.shape[0]) / stick.fps
    duration = stick.duration

    fig = figure_cls(figsize=(w / 100, h / 100), dpi=100, facecolor="white")
    canvas = canvas_cls(fig)
    u = h / 900
    margin = max(4.0, 16 * u)
    title_h = max(14.0, 54 * u)
    plot_h = h * 0.28
    fs_title = _pt(max(7.0, 26 * u))
    fs_small = _pt(max(5.0, 15 * u))
    fig.text(
        margin / w,
        1 - (title_h / 2) / h,
        title if title is not None else path.name,
        ha="left",
        va="center",
        fontsize=fs_title,
        fontweight="bold",
        color=_TRUNK,
        parse_math=False,
    )
    fig.text(
        1 - margin / w,
        1 - (title_h / 2) / h,
        f"{duration:.2f} s at {stick.fps:g} fps, {len(picks)} key poses (stillest hands)",
        ha="right",
        va="center",
        fontsize=fs_small,
        color=_MUTED,
    )
    n = len(picks)
    legend_h = max(10.0, 30 * u)
    area_h = h - title_h - plot_h - legend_h
    cap_h = max(10.0, 40 * u)
    # Frame the upper body (the gestures): from a little below the hips to the crown, over the
    # chosen poses only, at one scale for all; then the grid whose cells show them largest.
    pts = stick.positions[picks]
    crown = float(pts[..., 1].max())
    box = (float(pts[..., 0].min()), float(pts[..., 0].max()), -0.3 * max(crown, 1e-3), crown)
    layouts = []
    for nrows in range(1, min(n, 4) + 1):
        ncols = math.ceil(n / nrows)
        cell_w, cell_h = (w - margin) / ncols, area_h / nrows
        view_w, view_h = cell_w - margin, cell_h - cap_h
        if view_w >= 8 and view_h >= 8:
            layouts.append((_scale_common([box], view_w, view_h), nrows, ncols, view_w, view_h))
    if not layouts:
        raise InputError(f"size {w}x{h} is too small for {n} poses", hint="give a larger size")
    scale, nrows, ncols, view_w, view_h = min(layouts)
    cell_w, cell_h = (w - margin) / ncols, area_h / nrows
    stroke = float(np.clip(min(view_h, view_w * 1.5) / 60, 1.2, 7.0))
    starts = np.array([s for s, _, _ in word_list])
    for k, frame_index in enumerate(picks):
        row, col = divmod(k, ncols)
        x0 = margin + col * cell_w
        y0 = title_h + row * cell_h
        ax = _view_axes(fig, _fig_rect(w, h, x0, y0, view_w, view_h))
        xlim, ylim = _limits(box, scale=scale, w_px=view_w, h_px=view_h)
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        lines = _stick_lines(ax, stick, width_px=stroke, scale=scale, animated=False)
        _lines_set(lines, stick, stick.positions[frame_index], 0)
        t = frame_index / stick.fps
        caption = f"{k + 1}   {t:.2f} s"
        if word_list:
            i = int(np.searchsorted(starts, t, side="right")) - 1
            if i >= 0 and t < word_list[i][1] + 0.25:
                caption += f"   “{word_list[i][2]}”"
        fig.text(
            (x0 + view_w / 2) / w,
            1 - (y0 + view_h + cap_h / 2) / h,
            caption,
            ha="center",
            va="center",
            fontsize=fs_small,
            color=_TRUNK,
            parse_math=False,
        )

    left = max(30.0, 70 * u)
    bottom = max(14.0, 40 * u)
    ax = fig.add_axes(_fig_rect(w, h, left, h - plot_h, w - left - margin, plot_h - bottom))
    ax.plot(times, speed[:, 0], color=_RIGHT, lw=_pt(max(1.0, 1.6 * u)), label="right wrist")
    ax.plot(times, speed[:, 1], color=_LEFT, lw=_pt(max(1.0, 1.6 * u)), label="left wrist")
    top = float(speed.max()) * 1.25 if speed.max() > 0 else 1.0
    ax.set_xlim(0, duration)
    ax.set_ylim(0, top)
    ax.set_xlabel("time (s)", fontsize=fs_small, color=_MUTED, labelpad=1)
    ax.set_ylabel("wrist speed (cm/s)", fontsize=fs_small, color=_MUTED)
    ax.tick_params(labelsize=fs_small * 0.9, colors=_MUTED)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    band = (top * 0.86, top * 0.995)
    px_per_s = (w - left - margin) / duration
    char_px = fs_small * 0.9 * 100 / 72 * 0.6
    for n_word, (start, end, text) in enumerate(word_list):
        ax.axvspan(start, end, ymin=0.86, ymax=0.995, color=_WORD_FILL[n_word % 2], lw=0)
        if (end - start) * px_per_s > len(text) * char_px + 2:
            ax.text(
                (start + end) / 2,
                sum(band) / 2,
                text,
                ha="center",
                va="center",
                fontsize=fs_small * 0.9,
                color=_TRUNK,
                clip_on=True,
                parse_math=False,
            )
    for k, frame_index in enumerate(picks):
        t = frame_index / stick.fps
        ax.axvline(t, color=_MUTED, lw=_pt(1.0), ls="--", alpha=0.7)
        ax.text(
            t,
            top * 0.8,
            str(k + 1),
            ha="center",
            va="top",
            fontsize=fs_small,
            color=_TRUNK,
            bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "#c2c6cc", "lw": 0.6},
        )
    ax.legend(
        loc="lower left",
        bbox_to_anchor=(0.0, 1.0),
        ncol=2,
        fontsize=fs_small * 0.9,
        frameon=False,
        borderaxespad=0.2,
    )

    with atomic_path(out) as tmp:
        canvas.draw()
        # No "Software" tag: the same inputs then give the same bytes under any matplotlib.
        fig.savefig(tmp, format="png", dpi=100, metadata={"Software": None})
    return out
