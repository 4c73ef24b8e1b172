"""Preview renders: gestures as a stick-figure video with the speech, a GIF, or a contact sheet.

Every file of a render becomes one panel holding a front and a side view of the whole skeleton,
drawn hip-centric, as the gesture features see it. The stages, one file each:

- :mod:`.stick`: a BVH motion as a stick figure (points per frame, bones, their style);
- :mod:`.geometry`: the pure math (frame counts, motion sampled at video times, key poses,
  the audio envelope);
- :mod:`.canvas`: the matplotlib drawing of a video frame and of a contact sheet;
- :mod:`.ffmpeg`: the ffmpeg pipe and its arguments (MP4, GIF);
- :mod:`.api`: :func:`render_video` and :func:`render_sheet`, with their input and output checks.

Rendering needs the ``render`` extra (matplotlib, imageio-ffmpeg); both are imported only when
used, and a missing one is a :class:`~qpg_cli.errors.QpgError` with a hint.
"""

from .api import RenderReport, parse_size, render_sheet, render_video

__all__ = [
    "RenderReport",
    "parse_size",
    "render_sheet",
    "render_video",
]
