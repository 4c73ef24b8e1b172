"""Drawing a render with matplotlib: the video's reused canvas and the contact sheet's figure.

Each motion becomes one panel holding a front view and a side view of its stick figure
(:mod:`qpg_cli.render.stick`). The front view looks at the character's face (its right hand on
the viewer's left), the side view looks from its right (it faces the viewer's right).

The video uses matplotlib's Agg canvas with one figure per render: the static parts (titles,
time line, word spans, waveform) are drawn once and restored per frame, only the stick figures
and the cursor are redrawn every frame, and texts only when they change.

matplotlib is an optional dependency (the ``render`` extra): it is imported only inside the
functions that draw, so that importing this package without it gives a clear error on use.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import InputError, QpgError
from .stick import LEFT, RIGHT, TRUNK, Stick

_CURSOR = "#e4572e"
_MUTED = "#6b6f76"
_WORD_FILL = ("#dfe6ee", "#ccd6e2")

# Words around the cursor that the caption shows, in seconds before the current time.
_CAPTION_BACK = 2.5

# Horizontal (front: X, side: Z) and vertical (Y) axes of the two views.
_VIEWS = (("front", 0), ("side", 2))


def _view_box(stick: Stick, axis: int) -> tuple[float, float, float, float]:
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


def mpl_classes() -> tuple[Any, Any]:
    """matplotlib's Figure and Agg canvas (an optional dependency: qpg[render])."""
    # Imported here: matplotlib is an optional extra, missing it is a QpgError with a hint.
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise QpgError(
            "rendering needs matplotlib, which is not installed",
            hint="pip install 'qpg[render]'",
        ) from None
    return Figure, FigureCanvasAgg


def _fig_rect(fig_w: float, fig_h: float, x: float, y: float, w: float, h: float) -> list[float]:
    """Figure-fraction rectangle of a pixel box whose top-left corner is (x, y)."""
    return [x / fig_w, 1 - (y + h) / fig_h, w / fig_w, h / fig_h]


def _view_axes(fig: Any, rect: list[float]) -> Any:
    ax = fig.add_axes(rect)
    ax.set_axis_off()
    return ax


def _stick_lines(
    ax: Any, stick: Stick, *, width_px: float, scale: float, animated: bool
) -> list[Any]:
    """Line2D artists of ``stick`` added to ``ax``: one per drawing group, then the head.

    ``scale`` is the view's units per pixel (it sizes the head circle); the data is set by
    :func:`_lines_set`.
    """
    from matplotlib.lines import Line2D  # optional extra, see the module docstring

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
            markeredgecolor=TRUNK,
            markeredgewidth=_pt(width_px * 0.8),
            animated=animated,
        )
        ax.add_line(head)
        lines.append(head)
    return lines


def _lines_set(lines: list[Any], stick: Stick, pose: np.ndarray, axis: int) -> None:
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


class VideoCanvas:
    """One reused matplotlib figure; :meth:`frame` draws the figures for one instant."""

    def __init__(
        self,
        sticks: list[Stick],
        *,
        size: tuple[int, int],
        duration: float,
        title: str,
        words: list[tuple[float, float, str]],
        envelope: np.ndarray | None,
    ) -> None:
        # matplotlib is an optional extra (see the module docstring).
        from matplotlib.patches import Rectangle
        from matplotlib.transforms import Bbox

        figure_cls, canvas_cls = mpl_classes()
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
            color=TRUNK,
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
                    color=TRUNK,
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
                color=TRUNK,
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
                    color=TRUNK,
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


def sheet_figure(
    stick: Stick,
    *,
    picks: np.ndarray,
    speed: np.ndarray,
    words: list[tuple[float, float, str]],
    size: tuple[int, int],
    title: str,
) -> Any:
    """The contact sheet as a drawn-on matplotlib figure (its Agg canvas attached).

    Parameters
    ----------
    stick : Stick
        The motion.
    picks : np.ndarray, shape (n,)
        Frames of the key poses (:func:`qpg_cli.render.geometry.key_pose_frames`).
    speed : np.ndarray, shape (T, 2)
        Speed of the right and left wrist per frame, in cm/s.
    words : list of (start, end, text)
        Timed words, drawn along the top of the speed plot and under the poses they fall on.
    size : tuple of int
        (width, height) in pixels.
    title : str
        Title line.

    Raises
    ------
    InputError
        When ``size`` is too small for the poses.
    """
    figure_cls, canvas_cls = mpl_classes()
    w, h = size
    times = np.arange(stick.positions.shape[0]) / stick.fps
    duration = stick.duration

    fig = figure_cls(figsize=(w / 100, h / 100), dpi=100, facecolor="white")
    canvas_cls(fig)  # attaches itself to the figure as fig.canvas
    u = h / 900
    margin = max(4.0, 16 * u)
    title_h = max(14.0, 54 * u)
    plot_h = h * 0.28
    fs_title = _pt(max(7.0, 26 * u))
    fs_small = _pt(max(5.0, 15 * u))
    fig.text(
        margin / w,
        1 - (title_h / 2) / h,
        title,
        ha="left",
        va="center",
        fontsize=fs_title,
        fontweight="bold",
        color=TRUNK,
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
    starts = np.array([s for s, _, _ in words])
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
        if words:
            i = int(np.searchsorted(starts, t, side="right")) - 1
            if i >= 0 and t < words[i][1] + 0.25:
                caption += f"   “{words[i][2]}”"
        fig.text(
            (x0 + view_w / 2) / w,
            1 - (y0 + view_h + cap_h / 2) / h,
            caption,
            ha="center",
            va="center",
            fontsize=fs_small,
            color=TRUNK,
            parse_math=False,
        )

    left = max(30.0, 70 * u)
    bottom = max(14.0, 40 * u)
    ax = fig.add_axes(_fig_rect(w, h, left, h - plot_h, w - left - margin, plot_h - bottom))
    ax.plot(times, speed[:, 0], color=RIGHT, lw=_pt(max(1.0, 1.6 * u)), label="right wrist")
    ax.plot(times, speed[:, 1], color=LEFT, lw=_pt(max(1.0, 1.6 * u)), label="left wrist")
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
    for n_word, (start, end, text) in enumerate(words):
        ax.axvspan(start, end, ymin=0.86, ymax=0.995, color=_WORD_FILL[n_word % 2], lw=0)
        if (end - start) * px_per_s > len(text) * char_px + 2:
            ax.text(
                (start + end) / 2,
                sum(band) / 2,
                text,
                ha="center",
                va="center",
                fontsize=fs_small * 0.9,
                color=TRUNK,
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
            color=TRUNK,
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
    return fig
