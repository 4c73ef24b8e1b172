"""``qpg inspect``: say what BVH, audio, transcript and npz files, or corpus folders, hold.

:mod:`.paths` reads files and BEAT folders; :mod:`.beat2` BEAT2 folders and npz takes.
"""

from .paths import channel_summary, inspect_paths

__all__ = ["channel_summary", "inspect_paths"]
