"""The public API re-exported by ``qpg_cli``: every name resolves, importing it stays cheap, and
its misuses (a closed Matcher, one path for many) get a clear answer."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

import qpg_cli

HEAVY = ("numpy", "torch", "h5py", "librosa")


@pytest.mark.parametrize("name", qpg_cli.__all__)
def test_every_public_name_resolves_to_its_module_s_object(name):
    value = getattr(qpg_cli, name)
    if name != "__version__":
        module = importlib.import_module(qpg_cli._EXPORTS[name])
        assert value is getattr(module, name)
    assert name in dir(qpg_cli)


def test_the_readme_imports_keep_working():
    from qpg_cli.build import build_database
    from qpg_cli.match import Matcher, match_many, match_speech
    from qpg_cli.render import render_video

    assert qpg_cli.build_database is build_database and qpg_cli.render_video is render_video
    assert (qpg_cli.Matcher, qpg_cli.match_many) == (Matcher, match_many)
    assert qpg_cli.match_speech is match_speech


def test_an_unknown_name_is_an_attribute_error_and_submodules_still_import():
    with pytest.raises(AttributeError, match="has no attribute 'no_such_name'"):
        _ = qpg_cli.no_such_name
    from qpg_cli import errors, search  # submodules, not public names: imported as modules

    assert search.search_codes is qpg_cli.search_codes and errors.QpgError is qpg_cli.QpgError


def test_type_checkers_see_the_same_names():
    """The ``if TYPE_CHECKING:`` imports name exactly the lazily loaded names and modules."""
    tree = ast.parse(Path(qpg_cli.__file__).read_text())
    (block,) = [
        n for n in tree.body if isinstance(n, ast.If) and ast.unparse(n.test) == "TYPE_CHECKING"
    ]
    seen = {
        alias.name: f"qpg_cli.{node.module}"
        for node in block.body
        if isinstance(node, ast.ImportFrom)
        for alias in node.names
    }
    assert seen == qpg_cli._EXPORTS


@pytest.mark.parametrize(
    "code", ["import qpg_cli", "import qpg_cli.cli", "from qpg_cli import QpgError, __version__"]
)
def test_importing_qpg_cli_loads_no_numpy_torch_or_h5py(code):
    """What ``import qpg_cli`` and ``qpg --help`` cost: no heavy module until a name needs it."""
    check = f"{code}; import sys; print(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"{code} imports {out.stdout.strip()}"


@pytest.fixture(scope="module")
def clip(demo_corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three seconds of the demo test take, alone in a folder (no transcript beside it)."""
    import soundfile as sf

    from qpg_cli.audio import load_audio

    (wav,) = sorted(demo_corpus.glob("*/*_0_1_1.wav"))
    out = tmp_path_factory.mktemp("clip") / "clip.wav"
    sf.write(out, load_audio(wav)[: 16000 * 3], 16000)
    return out


def test_a_closed_matcher_says_so(demo_db, clip, tmp_path):
    from qpg_cli import DatabaseError, Matcher, QpgError

    matcher = Matcher(demo_db)
    matcher.close()
    with pytest.raises(DatabaseError, match="this Matcher is closed") as err:
        matcher.match(clip, out=tmp_path / "out.bvh")
    assert isinstance(err.value, QpgError) and "make a new Matcher" in str(err.value)
    with Matcher(demo_db) as matcher:
        pass
    with pytest.raises(DatabaseError, match="this Matcher is closed"):
        matcher.match(clip, out=tmp_path / "out.bvh")  # after its with block
    assert list(tmp_path.iterdir()) == []


def test_match_many_takes_one_path_as_a_list_of_one(demo_db, clip, tmp_path):
    from qpg_cli import match_many

    for one in (str(clip), clip):  # a str, and an os.PathLike: that recording, not characters
        report = match_many(one, out_dir=tmp_path / type(one).__name__, db=demo_db)
        assert report.failures == ()
        assert [r.speech for r in report.results] == [clip]
        assert report.results[0].result.out == tmp_path / type(one).__name__ / "clip.bvh"
