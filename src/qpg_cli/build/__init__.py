"""``qpg build-db``: learn the quantizers on a corpus and write one self-contained database.

The build, one file per topic (docs/method.md §8):

- :mod:`.api`: :func:`build_database` (settings, takes and splits, then the stages and the
  final write);
- :mod:`.presets`: the hyper-parameters of each ``--preset`` (:data:`PRESETS`);
- :mod:`.stages`: one function per stage (features, vqvae, phase, audio, text) over a
  :class:`~.stages.StageContext`, each resumable after an interruption;
- :mod:`.scratch`: the scratch folder ``<db>.partial`` (one HDF5 file per finished stage),
  the lock ``<db>.lock``, resume and cleanup;
- :mod:`.final`: the code tables and the final file, written fresh from the scratch files and
  renamed into place at the very end.

Only training takes become searchable; validation takes select models; test takes are recorded
in ``/takes`` (with their codes, for evaluation) but never searchable.
"""

from .api import build_database, default_output
from .presets import PRESETS, Preset
from .stages import BuildReport

__all__ = [
    "PRESETS",
    "BuildReport",
    "Preset",
    "build_database",
    "default_output",
]
