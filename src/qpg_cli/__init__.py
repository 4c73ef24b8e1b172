"""qpg: speech-driven upper-body gestures by quantized, phase-guided motion matching.

Data flow, one module per stage::

    corpus -> features -> models -> database -> match -> decode -> BVH

The command line (:mod:`qpg_cli.cli`) is a thin layer over the Python API, whose public names
are re-exported here: ``from qpg_cli import Matcher, MatchOptions, match_speech``. They are
loaded on first use (PEP 562), so ``import qpg_cli`` (and ``qpg --help``) stays cheap: no
numpy, torch or h5py until a name that needs them is touched.
"""

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (12 ms); checkers know it
__version__ = "0.1.0"

#: Each public name and the module that defines it.
_EXPORTS = {
    "match_speech": "qpg_cli.match",
    "match_many": "qpg_cli.match",
    "Matcher": "qpg_cli.match",
    "MatchResult": "qpg_cli.match",
    "MatchOptions": "qpg_cli.options",
    "DecodeMode": "qpg_cli.options",
    "build_database": "qpg_cli.build",
    "open_database": "qpg_cli.database",
    "search_codes": "qpg_cli.search",
    "render_video": "qpg_cli.render",
    "QpgError": "qpg_cli.errors",
    "InputError": "qpg_cli.errors",
    "BvhError": "qpg_cli.errors",
    "AudioError": "qpg_cli.errors",
    "TranscriptError": "qpg_cli.errors",
    "CorpusError": "qpg_cli.errors",
    "DatabaseError": "qpg_cli.errors",
    "OutputError": "qpg_cli.errors",
}

__all__ = ["__version__", *_EXPORTS]

if TYPE_CHECKING:  # what type checkers see (the same names as _EXPORTS: tests/test_api.py)
    from .build import build_database as build_database
    from .database import open_database as open_database
    from .errors import AudioError as AudioError
    from .errors import BvhError as BvhError
    from .errors import CorpusError as CorpusError
    from .errors import DatabaseError as DatabaseError
    from .errors import InputError as InputError
    from .errors import OutputError as OutputError
    from .errors import QpgError as QpgError
    from .errors import TranscriptError as TranscriptError
    from .match import Matcher as Matcher
    from .match import MatchResult as MatchResult
    from .match import match_many as match_many
    from .match import match_speech as match_speech
    from .options import DecodeMode as DecodeMode
    from .options import MatchOptions as MatchOptions
    from .render import render_video as render_video
    from .search import search_codes as search_codes


def __getattr__(name: str) -> object:
    """Load a public name from its module on first use, then keep it here."""
    module = _EXPORTS.get(name)
    if module is None:
        # also how ``from qpg_cli import search`` finds that a submodule is meant
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    # __import__ rather than importlib.import_module: importing importlib (and the warnings
    # module it pulls in) would cost as much as the rest of `import qpg_cli`
    value = getattr(__import__(module, fromlist=[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
