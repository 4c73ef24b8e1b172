"""``MatchOptions``: every field reaches the command line, the Python API and the service (and its
OpenAPI description), and the value itself keeps its rules (frozen, checked when made).

The tests are parametrised over the dataclass's fields: a field added to ``MatchOptions``
without a flag, a form field or a place in the trace fails here, so that the lists of options
can never drift apart again (issue 24).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import pytest
import soundfile as sf
from click.testing import CliRunner

import qpg_cli
import qpg_cli.match
from qpg_cli.cli import main
from qpg_cli.constants import ENGINES, FEATURE_FPS, FPS_RANGE, UPPER_BODY_JOINTS
from qpg_cli.database import open_database
from qpg_cli.errors import MAX_SEED, InputError
from qpg_cli.options import DEFAULT_DECODE, DecodeMode, MatchOptions
from retarget_helpers import mixamo_apose

FIELDS = [f.name for f in dataclasses.fields(MatchOptions)]

#: Each field's flag, as a user types it; the service's form field is the same name with
#: underscores (``no_audio``).
FLAGS = {
    "seed": "--seed",
    "use_audio": "--no-audio",
    "use_text": "--no-text",
    "use_phase": "--no-phase",
    "speaker": "--speaker",
    "decode": "--decode",
    "engine": "--engine",
    "fps": "--fps",
    "target": "--target",
    "joint_map": "--joint-map",
    "in_place": "--in-place",
}

#: A value other than the default for each field (the speaker: the demo database's only one;
#: the files: :func:`character_files` writes them, tests that read them run in their folder).
OTHER = {
    "seed": 7,
    "use_audio": False,
    "use_text": False,
    "use_phase": False,
    "speaker": 1,
    "decode": DecodeMode.VQVAE,
    "engine": "reference",
    "fps": 30.0,
    "target": Path("character.bvh"),
    "joint_map": Path("character.map"),
    "in_place": True,
}

#: Fields that only go with others (the joint map names the target's joints).
NEEDS = {"joint_map": ("target",)}
#: The frame rate of the character :func:`character_files` writes: the output's with --target.
CHARACTER_FPS = 30.0


def alone(field: str) -> dict[str, object]:
    """:func:`other`'s value of ``field``, with the fields it needs (and nothing else)."""
    return {name: other(name) for name in (*NEEDS.get(field, ()), field)}


def traced(value: object) -> object:
    """A value as a trace (JSON) reports it."""
    return str(value) if isinstance(value, Path) else value


def other(field: str) -> object:
    """The non-default value of ``field``; a new field must say one here (and have a flag)."""
    assert field in OTHER and field in FLAGS, f"MatchOptions.{field}: add it to OTHER and FLAGS"
    return OTHER[field]


def as_flags(field: str) -> list[str]:
    """The command line that asks for :func:`other`'s value of ``field``."""
    value = other(field)
    return [FLAGS[field]] if isinstance(value, bool) else [FLAGS[field], str(value)]


def character_files(folder: Path) -> Path:
    """Write :data:`OTHER`'s target and joint map into ``folder``: a Mixamo-named character in
    an A-pose at 30 fps, and a joint map that pairs its joints as the built-in table does."""
    from qpg_cli.bvh import write_bvh
    from qpg_cli.retarget import TABLES

    character = mixamo_apose()
    write_bvh(folder / OTHER["target"], character)
    names = set(character.skeleton.names)
    lines = [f"{joint} {bone}" for bone, joint in TABLES["mixamo"].items() if joint in names]
    (folder / OTHER["joint_map"]).write_text("\n".join(lines) + "\n")
    return folder


def form_name(field: str) -> str:
    return FLAGS[field].removeprefix("--").replace("-", "_")


def as_form_text(field: str) -> str:
    """:func:`other`'s value of ``field`` as a form sends it (text; a negated flag is ``1``)."""
    value = other(field)
    return "1" if isinstance(value, bool) else str(value)


def invoke(*args: object):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_the_tables_of_this_test_name_every_field_and_nothing_else():
    assert set(FLAGS) == set(FIELDS) and set(OTHER) == set(FIELDS)
    defaults = MatchOptions()
    assert all(getattr(defaults, f) != OTHER[f] for f in FIELDS)  # truly not the defaults


# --- the command line ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def helps() -> dict[str, str]:
    out = {}
    for command in ("match", "match-many"):
        result = invoke(command, "--help")
        assert result.exit_code == 0, result.output
        out[command] = result.output
    return out


@pytest.mark.parametrize("command", ["match", "match-many"])
@pytest.mark.parametrize("field", FIELDS)
def test_help_lists_a_flag_for_every_field(helps, command, field):
    assert f"{FLAGS[field]} " in helps[command]  # "--seed INTEGER", "--no-audio  Ablation: ..."


def test_help_shows_the_choices_and_defaults_of_the_dataclass(helps):
    for text in (" ".join(h.split()) for h in helps.values()):  # unwrapped
        assert "--decode [vqvae|frames|hybrid]" in text and "--engine [fast|reference]" in text
        assert "[default: frames]" in text and "[default: fast]" in text
        assert "[default: 60.0]" in text and "[default: 0]" in text


@pytest.mark.parametrize("command", ["match", "match-many"])
@pytest.mark.parametrize("field", FIELDS)
def test_a_flag_reaches_the_options_of_the_match(command, field, monkeypatch, tmp_path):
    """Each flag alone gives the options with that field changed and every other at its
    default (the API function is replaced: what it is given is what is checked)."""
    seen = []

    def stand_in(*args, options, **kwargs):
        seen.append(options)
        raise InputError("stop here")  # the CLI's one-line error, after the options were made

    api = "match_speech" if command == "match" else "match_many"
    for name in ("a.wav", "db.h5"):  # inputs that exist: the stand-in never reads them
        (tmp_path / name).write_bytes(b"x")
    monkeypatch.setattr(qpg_cli.match, api, stand_in)
    out = ["-o", tmp_path / "o.bvh"] if command == "match" else ["-d", tmp_path / "out"]
    flags = [flag for name in alone(field) for flag in as_flags(name)]
    result = invoke(command, tmp_path / "a.wav", *out, "--db", tmp_path / "db.h5", *flags)
    assert result.exit_code == 2 and "stop here" in result.output, result.output
    assert seen == [MatchOptions(**alone(field))]


@pytest.fixture(scope="module")
def clip(demo_corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three seconds of the demo test take with its words beside it (``clip.tsv``), and the
    character files of :data:`OTHER` in its folder."""
    from qpg_cli.audio import load_audio
    from qpg_cli.transcript import read_transcript

    (wav,) = sorted(demo_corpus.glob("*/*_0_1_1.wav"))
    folder = tmp_path_factory.mktemp("options-clip")
    sf.write(folder / "clip.wav", load_audio(wav)[: 16000 * 3], 16000)
    words = read_transcript(wav.with_suffix(".TextGrid")).clip(3.0)[0].words
    assert words
    (folder / "clip.tsv").write_text("".join(f"{w.start}\t{w.end}\t{w.text}\n" for w in words))
    character_files(folder)
    return folder / "clip.wav"


def test_the_demo_database_holds_the_speaker_asked_for(demo_db):
    with open_database(demo_db) as db:
        assert db.speakers == [OTHER["speaker"]]


@pytest.mark.parametrize("command", ["match", "match-many"])
def test_every_flag_at_once_reaches_a_real_match_and_its_trace(
    demo_db, clip, command, tmp_path, monkeypatch
):
    """All fields changed in one run of the command: the trace reports each (its keys are the
    fields' names), and the BVH has the frame rate asked for (the character's: both 30)."""
    from qpg_cli.bvh import read_bvh

    monkeypatch.chdir(clip.parent)  # where the character's files are
    assert OTHER["fps"] == CHARACTER_FPS
    flags = [flag for field in FIELDS for flag in as_flags(field)]
    if command == "match":
        bvh, trace = tmp_path / "o.bvh", tmp_path / "o.json"
        where = [clip.with_suffix(".tsv"), "-o", bvh, "--trace", trace]
    else:
        bvh, trace = tmp_path / "out" / "clip.bvh", tmp_path / "out" / "clip.trace.json"
        where = ["-d", tmp_path / "out", "--traces"]
    result = invoke(command, clip, *where, "--db", demo_db, *flags)
    assert result.exit_code == 0, result.output
    data = json.loads(trace.read_text())
    assert {field: data[field] for field in FIELDS} == {f: traced(v) for f, v in OTHER.items()}
    assert data["ties"] == "first"  # the vqvae decode's search
    assert read_bvh(bvh).frame_time == pytest.approx(1 / OTHER["fps"], abs=1e-6)  # 6 decimals


# --- the Python API -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def matcher(demo_db: Path):
    with qpg_cli.Matcher(demo_db) as m:
        yield m


@pytest.mark.parametrize("field", FIELDS)
def test_matcher_match_takes_every_field(matcher, clip, field, monkeypatch):
    monkeypatch.chdir(clip.parent)  # where the character's files are
    options = qpg_cli.MatchOptions(**alone(field))
    result = matcher.match(clip, clip.with_suffix(".tsv"), out=None, options=options, trace=True)
    assert result.options == options and result.out is None
    # the output's frame rate: the character's with a target
    fps = CHARACTER_FPS if options.target is not None else options.fps
    assert result.fps == fps and result.n_frames == round(result.duration * fps)
    # the character's options are traced when given (a trace without them is as it was)
    default = MatchOptions()
    assert {f: result.trace.get(f, traced(getattr(default, f))) for f in FIELDS} == {
        f: traced(getattr(options, f)) if f != "fps" else fps for f in FIELDS
    }  # the changed field, and every other at its default
    assert (result.words is None) == (not options.use_text)


# --- the service --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def match_body(demo_db: Path) -> dict:
    """The /v1/match request body's properties in the app's OpenAPI document (as /docs shows
    it; making the document starts no worker)."""
    from qpg_cli.serve import create_app

    spec = create_app(demo_db, warm_up=False).openapi()
    body = spec["paths"]["/v1/match"]["post"]["requestBody"]["content"]["multipart/form-data"]
    return body["schema"]["properties"]


@pytest.mark.parametrize("field", FIELDS)
def test_the_service_parses_every_field_as_the_cli_names_it(field):
    from qpg_cli.serve.options import FILE_FIELDS, FORM_FIELDS, parse_options

    name = form_name(field)
    assert FORM_FIELDS[name].name == field
    fields, files = {}, {}  # the options that are files are uploads (their paths, saved)
    for f in alone(field):
        if isinstance(other(f), Path):
            assert form_name(f) in FILE_FIELDS
            files[form_name(f)] = other(f)
        else:
            fields[form_name(f)] = as_form_text(f)
    assert parse_options(fields, files) == MatchOptions(**alone(field))


@pytest.mark.parametrize("field", FIELDS)
def test_the_openapi_body_documents_every_field(match_body, field):
    f = next(f for f in dataclasses.fields(MatchOptions) if f.name == field)
    spec = f.metadata["qpg"]
    schema = match_body[form_name(field)]
    assert schema["description"] == spec.help
    default = MatchOptions().to_outside()[form_name(field)]
    assert schema.get("default") == default  # None: no default (the speaker)
    assert schema.get("enum") == (list(spec.choices) or None)
    assert (schema.get("minimum"), schema.get("maximum")) == (spec.minimum, spec.maximum)
    value = other(field)
    kinds = ((bool, "boolean"), (int, "integer"), (float, "number"), (str | Path, "string"))
    assert schema["type"] == next(kind for t, kind in kinds if isinstance(value, t))
    # a file is an upload field
    assert (schema.get("format") == "binary") == isinstance(value, Path) == spec.path


def test_the_openapi_body_says_what_it_used_to_leave_out(match_body):
    """The drift issue 24 found: no ``speaker``, the fps default a literal, ``engine`` without
    a default."""
    assert match_body["speaker"]["type"] == "integer" and "default" not in match_body["speaker"]
    assert match_body["fps"]["default"] == FEATURE_FPS
    assert [match_body["fps"]["minimum"], match_body["fps"]["maximum"]] == list(FPS_RANGE)
    assert match_body["engine"] == {**match_body["engine"], "default": "fast", "enum": [*ENGINES]}
    assert match_body["decode"]["enum"] == ["vqvae", "frames", "hybrid"]
    assert match_body["seed"]["maximum"] == MAX_SEED
    assert {"speech", "transcript"} <= set(match_body)


# --- the value ----------------------------------------------------------------------------------


def test_options_are_frozen_hashable_and_equal_by_value():
    options = MatchOptions(seed=3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        options.seed = 4  # type: ignore[misc]
    # a decode mode by name, an fps as int: the same options, one dict key
    same = {MatchOptions(), MatchOptions(decode="frames"), MatchOptions(fps=60), MatchOptions()}
    assert len(same) == 1 and hash(MatchOptions(decode="hybrid")) == hash(
        MatchOptions(decode=DecodeMode.HYBRID)
    )
    assert MatchOptions(decode="vqvae").decode is DecodeMode.VQVAE
    # a file by name or as a Path: the same options
    assert MatchOptions(target="c.bvh") == MatchOptions(target=Path("c.bvh"))
    assert isinstance(MatchOptions(target="c.bvh").target, Path)
    assert isinstance(MatchOptions(fps=24).fps, float)
    assert options.replace(seed=4) == MatchOptions(seed=4) and options.seed == 3


@pytest.mark.parametrize(
    ("field", "value", "words"),
    [
        ("seed", -1, "seed -1 is outside 0 to 4294967295"),
        ("seed", 2**32, "seed 4294967296 is outside 0 to 4294967295"),
        ("seed", 1.5, "seed 1.5 is not a whole number"),
        ("seed", True, "seed True is not a whole number"),
        ("fps", math.nan, "fps nan is outside 1 to 1000"),
        ("fps", math.inf, "fps inf is outside 1 to 1000"),
        ("fps", 0, "fps 0 is outside 1 to 1000"),
        ("fps", 1e9, "fps 1e+09 is outside 1 to 1000"),
        ("engine", "x", "unknown engine 'x' (use fast or reference)"),
        ("decode", "x", "unknown decode mode 'x' (use vqvae, frames, hybrid)"),
        ("speaker", True, "speaker True is not a whole number"),
        ("speaker", "2", "speaker '2' is not a whole number"),
        ("use_audio", "yes", "use_audio must be True or False, not 'yes'"),
        ("in_place", 1, "in_place must be True or False, not 1"),
        ("target", 5, "target must be a file path, not 5"),
        ("target", "", "target must be a file path, not ''"),
        ("joint_map", "m.txt", "joint_map is given without target"),
    ],
)
def test_a_value_the_option_does_not_take_is_one_line_when_made(field, value, words):
    with pytest.raises(InputError) as made:
        MatchOptions(**{field: value})
    assert str(made.value).startswith(words) and "\n" not in str(made.value)
    with pytest.raises(InputError, match="^" + re.escape(words.split(" (")[0])):
        MatchOptions().replace(**{field: value})  # a copy is checked as a new value is


def test_an_unknown_outside_name_lists_the_options():
    with pytest.raises(InputError, match=r"unknown option 'no_rhythm'.*no_audio"):
        MatchOptions.from_outside({"no_rhythm": True})


@pytest.mark.parametrize(
    "options",
    [
        MatchOptions(),
        MatchOptions(seed=MAX_SEED, use_audio=False, decode="hybrid", fps=1000),
        MatchOptions(use_text=False, use_phase=False, speaker=2, engine="reference", fps=1),
        MatchOptions(target="a b/c.bvh", in_place=True),
        MatchOptions(**OTHER),
    ],
    ids=["defaults", "extremes", "others", "character", "all-changed"],
)
def test_outside_values_round_trip(options):
    outside = options.to_outside()
    assert MatchOptions.from_outside(outside) == options
    assert json.loads(json.dumps(outside)) == outside  # JSON-ready
    assert set(outside) == {form_name(f) for f in FIELDS}


def test_only_a_known_speaker_passes_the_database_check(demo_db):
    with open_database(demo_db) as db:
        assert MatchOptions(speaker=OTHER["speaker"]).checked(db).speaker == OTHER["speaker"]
        assert MatchOptions().checked(db) == MatchOptions()
        with pytest.raises(InputError, match="speaker 99"):
            MatchOptions(speaker=99).checked(db)


def test_each_decode_mode_carries_its_rules():
    stored = ["Spine", "RightHandIndex1", "Neck", "LeftHandThumb1"]  # in the database's order
    assert {"Spine", "Neck"} <= set(UPPER_BODY_JOINTS)
    rules = {mode: (mode.needs_vqvae, mode.joins_ties, mode.plays_frames) for mode in DecodeMode}
    assert rules == {
        DecodeMode.FRAMES: (False, True, True),
        DecodeMode.HYBRID: (True, False, True),
        DecodeMode.VQVAE: (True, False, False),
    }
    played = {m: m.played_joints(stored, decoded=UPPER_BODY_JOINTS) for m in DecodeMode}
    assert played[DecodeMode.FRAMES] == stored
    assert played[DecodeMode.HYBRID] == ["RightHandIndex1", "LeftHandThumb1"]
    assert played[DecodeMode.VQVAE] == []
    assert DEFAULT_DECODE is DecodeMode.FRAMES is MatchOptions().decode
    assert [m.value for m in DecodeMode] == ["vqvae", "frames", "hybrid"]
