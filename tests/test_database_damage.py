"""Damaged databases, as a user meets them: one ``error:`` line naming the file and the table.

Each case copies the session's small database, damages one thing with h5py in a way that passes
the old top-level checks (the file opens, has a schema_version and every group), and runs
``qpg info`` and ``qpg match`` on it. Before the schema was checked at open, these gave
IndexError, KeyError or TypeError tracebacks in ``match``, or ``info`` printed a report of a
wrongly shaped file and exited 0. A healthy database held open by a writer is reported as in use,
not as damaged.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from qpg_cli.cli import main
from qpg_cli.database import open_database
from qpg_cli.database.schema import _TOKENIZER_ENTRIES
from qpg_cli.errors import DatabaseError
from qpg_cli.models.vqvae import GestureVQVAE
from qpg_cli.models.weights import load_module
from qpg_cli.tokens import tokenizer_from_arrays, tokenizer_kinds

Damage = Callable[[h5py.File, Path], None]


def invoke(*args: str | Path):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def speech(demo_db: Path, demo_corpus: Path) -> tuple[Path, Path]:
    """The held-out test take's recording and transcript (a real input for ``qpg match``)."""
    with open_database(demo_db) as db:
        stem = next(t.stem for t in db.takes if t.split == "test")
    wav = next(demo_corpus.rglob(f"{stem}.wav"))
    return wav, wav.with_suffix(".TextGrid")


def _replace(f: h5py.File, name: str, data: np.ndarray | h5py.ExternalLink) -> None:
    del f[name]
    f[name] = data


def _set(name: str, index: int, value: object) -> Damage:
    def damage(f: h5py.File, folder: Path) -> None:
        f[name][index] = value

    return damage


def _retype(name: str, dtype: type) -> Damage:
    def damage(f: h5py.File, folder: Path) -> None:
        _replace(f, name, f[name][()].astype(dtype))

    return damage


def _attr(group: str, name: str, value: object) -> Damage:
    def damage(f: h5py.File, folder: Path) -> None:
        f[group].attrs[name] = value

    return damage


def _reshape(name: str, shape: tuple[int, ...]) -> Damage:
    def damage(f: h5py.File, folder: Path) -> None:
        _replace(f, name, f[name][()].reshape(shape))

    return damage


def _cut(name: str, rows: slice | tuple[slice, slice]) -> Damage:
    def damage(f: h5py.File, folder: Path) -> None:
        _replace(f, name, f[name][rows])

    return damage


def _external_link(f: h5py.File, folder: Path) -> None:
    # the other file holds exactly the table, so the link resolves: refused all the same
    with h5py.File(folder / "other.h5", "w") as other:
        other["vectors"] = f["text/vectors"][()]
    _replace(f, "text/vectors", h5py.ExternalLink(str(folder / "other.h5"), "/vectors"))


def _external_storage(f: h5py.File, folder: Path) -> None:
    data = f["text/index"][()]
    raw = folder / "index.bin"
    raw.write_bytes(data.tobytes())
    del f["text/index"]
    f.create_dataset(
        "text/index", shape=data.shape, dtype=data.dtype, external=[(raw, 0, data.nbytes)]
    )


def _config(text: object) -> Damage:
    return _attr("/", "config", text)


def _config_key(key: str, value: object) -> Damage:
    def damage(f: h5py.File, folder: Path) -> None:
        config = json.loads(f.attrs["config"])
        config[key] = value
        f.attrs["config"] = json.dumps(config)

    return damage


def _take_codes_past_the_end(f: h5py.File, folder: Path) -> None:
    f["takes/code_start"][-1] = len(f["takes/codes"]) - 1


def _weight_float64(f: h5py.File, folder: Path) -> None:
    _replace(
        f,
        "models/vqvae/decoder.blocks.0.0.units.0.conv.bias",
        f["models/vqvae/decoder.blocks.0.0.units.0.conv.bias"][()].astype(np.float64),
    )


def _delete(name: str) -> Damage:
    def damage(f: h5py.File, folder: Path) -> None:
        del f[name]

    return damage


# (id, damage, what the line must name)
DAMAGES: list[tuple[str, Damage, tuple[str, ...]]] = [
    ("codes-reshaped", _reshape("gesture/codes", (-1, 2)), ("/gesture/codes", "shape")),
    ("take-codes-reshaped", _reshape("takes/codes", (-1, 10)), ("/takes/codes", "shape")),
    ("n-codes-reshaped", _reshape("takes/n_codes", (2, 5)), ("/takes/n_codes", "shape")),
    ("code-out-of-codebook", _set("gesture/codes", 5, 128), ("/gesture/codes", "128")),
    ("take-code-negative", _set("takes/codes", 7, -3), ("/takes/codes", "-3")),
    ("candidate-out-of-range", _set("gesture/candidates", -1, 10**6), ("/gesture/candidates",)),
    ("text-index-out-of-range", _set("text/index", 0, 10**5), ("/text/index", "100000")),
    ("take-index-out-of-range", _set("gesture/take", 3, 99), ("/gesture/take", "99")),
    ("window-symbol-past-padding", _set("audio/windows", 0, 10), ("/audio/windows", "10")),
    (
        "code-distance-float64",
        _retype("gesture/code_distance", np.float64),
        ("/gesture/code_distance", "float64", "float32"),
    ),
    ("phase-nan", _set("phase/features", 0, np.nan), ("/phase/features", "non-finite")),
    ("phase-float64", _retype("phase/features", np.float64), ("/phase/features", "float64")),
    ("norm-float64", _retype("gesture/norm_std", np.float64), ("/gesture/norm_std", "float64")),
    ("usage-float32", _retype("gesture/usage", np.float32), ("/gesture/usage", "int64")),
    ("weights-float64", _weight_float64, ("/models/vqvae/decoder", "float64")),
    ("config-not-json", _config("{not json"), ("config", "JSON")),
    ("config-not-a-string", _config(7), ("config", "integer")),
    ("config-a-json-list", _config("[1, 2]"), ("config", "object")),
    ("config-fps-a-word", _config_key("feature_fps", "fast"), ("feature_fps", "fast")),
    ("schema-version-a-string", _attr("/", "schema_version", "2"), ("schema_version", "'2'")),
    ("external-link", _external_link, ("/text/vectors", "other.h5")),
    ("external-storage", _external_storage, ("/text/index", "other files")),
    ("table-missing", _delete("gesture/usage"), ("/gesture/usage", "missing")),
    ("tokenizer-table-missing", _delete("audio/tokenizer/levels"), ("/audio/tokenizer/levels",)),
    (
        "windows-too-narrow",
        _cut("audio/windows", (slice(None), slice(0, 9))),
        ("/audio/windows", "W = 11"),
    ),
    ("phase-rows-missing", _cut("phase/features", slice(0, -8)), ("/phase/features", "8*P")),
    ("has-text-short", _cut("text/has_text", slice(0, -1)), ("/text/has_text", "P = ")),
    (
        "text-vectors-narrow",
        _cut("text/vectors", (slice(None), slice(0, 100))),
        ("/text/vectors", "T = 384"),
    ),
    ("rest-pose-short", _cut("skeleton/rest", slice(0, -3)), ("/skeleton/rest", "channels")),
    ("split-unknown", _set("takes/split", 0, "bogus"), ("/takes/split", "bogus")),
    ("take-codes-past-the-end", _take_codes_past_the_end, ("/takes/codes", "past the end")),
    ("frame-time-a-string", _attr("skeleton", "frame_time", "x"), ("frame_time", "/skeleton")),
    (
        "model-quality-a-string",
        _attr("models/vqvae", "val_error_deg", "x"),
        ("val_error_deg", "/models/vqvae"),
    ),
]


def _assert_one_error_line(result, db: Path, names: tuple[str, ...]) -> str:
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit), result.exception  # no traceback
    lines = result.output.splitlines()
    assert len(lines) == 1, result.output
    assert lines[0].startswith(f"error: {db}: "), lines[0]
    for name in names:
        assert name in lines[0], (name, lines[0])
    assert "Traceback" not in result.output
    return lines[0]


@pytest.mark.parametrize(("damage", "names"), [d[1:] for d in DAMAGES], ids=[d[0] for d in DAMAGES])
def test_damaged_database_is_refused_in_one_line_by_info_and_match(
    demo_db: Path, speech: tuple[Path, Path], tmp_path: Path, damage: Damage, names: tuple[str, ...]
):
    db = tmp_path / "damaged.h5"
    shutil.copy(demo_db, db)
    with h5py.File(db, "a") as f:
        damage(f, tmp_path)
    _assert_one_error_line(invoke("info", db), db, names)
    out = tmp_path / "out.bvh"
    result = invoke("match", *speech, "--db", db, "-o", out, "--trace", tmp_path / "out.json")
    line = _assert_one_error_line(result, db, names)
    assert "rebuild it with qpg build-db" in line
    assert not out.exists() and not (tmp_path / "out.json").exists()
    with pytest.raises(DatabaseError):  # the API refuses it the same way
        open_database(db)


def test_an_undamaged_copy_is_accepted_and_reads_the_file_s_own_tables(demo_db: Path, tmp_path):
    """The control of the cases above (the copy alone changes nothing), and the arrays that the
    check at open hands to the reader are the file's own."""
    db = tmp_path / "copy.h5"
    shutil.copy(demo_db, db)
    result = invoke("info", db)
    assert result.exit_code == 0, result.output
    with open_database(db) as database, h5py.File(db, "r") as f:
        assert np.array_equal(database.codes, f["gesture/codes"][()])
        assert np.array_equal(database.candidates, f["gesture/candidates"][()])
        assert np.array_equal(database.audio_windows, f["audio/windows"][()])
        assert np.array_equal(database.text_index, f["text/index"][()])
        assert [t.n_codes for t in database.takes] == list(f["takes/n_codes"][()])
        assert [t.split for t in database.takes] == list(f["takes/split"].asstr()[()])


def test_load_module_refuses_weights_of_another_type_or_in_another_file(demo_db, tmp_path):
    """The model loader (also used for FGD extractor files) checks its own group: a float64 entry
    is not what save_module writes, and an entry linked from another file is not in the file."""
    db = tmp_path / "db.h5"
    shutil.copy(demo_db, db)
    key = "decoder.blocks.0.0.units.0.conv.bias"
    with h5py.File(db, "a") as f:
        _weight_float64(f, tmp_path)
    with h5py.File(db, "r") as f, pytest.raises(DatabaseError, match=f"'{key}'.*float64"):
        load_module(f["models/vqvae"], GestureVQVAE)
    with h5py.File(db, "a") as f:
        with h5py.File(tmp_path / "w.h5", "w") as other:
            other["w"] = f[f"models/vqvae/{key}"][()].astype(np.float32)
        _replace(f, f"models/vqvae/{key}", h5py.ExternalLink(str(tmp_path / "w.h5"), "/w"))
    with h5py.File(db, "r") as f, pytest.raises(DatabaseError, match="another file"):
        load_module(f["models/vqvae"], GestureVQVAE)


_HOLD_OPEN = """
import sys, h5py
f = h5py.File(sys.argv[1], "a")
print("open", flush=True)
sys.stdin.read()
f.close()
"""


@pytest.mark.skipif(
    os.environ.get("HDF5_USE_FILE_LOCKING", "").upper() in ("FALSE", "0"),
    reason="HDF5 file locking is switched off",
)
def test_a_database_open_for_writing_elsewhere_is_reported_in_use_not_damaged(
    demo_db: Path, speech: tuple[Path, Path], tmp_path: Path
):
    db = tmp_path / "busy.h5"
    shutil.copy(demo_db, db)
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD_OPEN, str(db)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "open"
        for args in (("info", db), ("match", *speech, "--db", db, "-o", tmp_path / "o.bvh")):
            line = _assert_one_error_line(invoke(*args), db, ("locked", "open for writing"))
            # a healthy file: never the advice to throw it away
            assert "rebuild" not in line and "damaged" not in line and "truncated" not in line
    finally:
        assert holder.stdin is not None
        holder.stdin.close()
        holder.wait(timeout=60)
    assert holder.returncode == 0
    assert invoke("info", db).exit_code == 0  # once the writer has closed it, the same file opens


def test_the_check_at_open_knows_every_tokenizer_and_counts_its_entries_as_it_does(demo_db):
    # the check reads a tokenizer's entry count from its arrays without building it (that would
    # import torch for `qpg info`): it must agree with the tokenizer itself, for every kind
    assert set(_TOKENIZER_ENTRIES) == set(tokenizer_kinds())
    with h5py.File(demo_db, "r") as h5:
        group = h5["audio/tokenizer"]
        kind = group.attrs["name"]
        arrays = {key: group[key][()] for key in group}
        key, _, entries = _TOKENIZER_ENTRIES[kind]
        assert entries(group[key].shape) == tokenizer_from_arrays(kind, arrays).entries
