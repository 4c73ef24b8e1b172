"""``qpg serve`` through real uvicorn processes: what an application that posts speech relies on.

The servers run the installed ``qpg serve`` on free loopback ports with the tiny test database;
every answer is checked against what ``qpg match`` does with the same files.
"""

from __future__ import annotations

import base64
import json
import re
import shutil
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import soundfile as sf

from serve_helpers import QPG, ServerProcess, partial_upload

pytestmark = pytest.mark.slow

TIMEOUT = httpx.Timeout(300.0)


@pytest.fixture(scope="module")
def take(demo_corpus: Path) -> Path:
    """A take of the test corpus (``.wav`` and ``.TextGrid`` beside this stem)."""
    return sorted(demo_corpus.glob("*/*.wav"))[0].with_suffix("")


@pytest.fixture(scope="module")
def tmp_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The TMPDIR of the main server: it must hold nothing but its empty upload folder."""
    return tmp_path_factory.mktemp("server-tmp")


@pytest.fixture(scope="module")
def server(demo_db: Path, tmp_dir: Path):
    """One worker, no queue (a second request while one runs gets 503), small limits."""
    proc = ServerProcess(
        ["--db", str(demo_db), "--queue", "0", "--max-upload-mb", "3", "--max-seconds", "45"],
        env={"TMPDIR": str(tmp_dir)},
    )
    yield proc
    proc.stop()


def _cli_match(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [QPG, "match", *args], cwd=cwd, capture_output=True, text=True, timeout=600
    )


def _files(take: Path, transcript: bool = True) -> dict:
    files = {"speech": (take.name + ".wav", take.with_suffix(".wav").read_bytes())}
    if transcript:
        files["transcript"] = (take.name + ".TextGrid", take.with_suffix(".TextGrid").read_bytes())
    return files


def _upload_folders(tmp_dir: Path) -> list[Path]:
    return [p for p in tmp_dir.rglob("*") if p.is_dir()]


def test_match_is_byte_identical_to_qpg_match(server, take, demo_db, tmp_path):
    options = {"seed": "3", "fps": "30", "no_phase": "1"}
    r = httpx.post(f"{server.url}/v1/match", files=_files(take), data=options, timeout=TIMEOUT)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/plain")
    cli = _cli_match(
        [
            str(take.with_suffix(".wav")),
            str(take.with_suffix(".TextGrid")),
            "--db",
            str(demo_db.resolve()),
            "--seed",
            "3",
            "--fps",
            "30",
            "--no-phase",
            "-o",
            "cli.bvh",
            "--trace",
            "cli.json",
        ],
        tmp_path,
    )
    assert cli.returncode == 0, cli.stderr
    assert r.content == (tmp_path / "cli.bvh").read_bytes()
    # ?trace=1: the same BVH and the trace qpg match --trace writes
    r = httpx.post(
        f"{server.url}/v1/match?trace=1", files=_files(take), data=options, timeout=TIMEOUT
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["bvh"].encode() == (tmp_path / "cli.bvh").read_bytes()
    assert body["trace"] == json.loads((tmp_path / "cli.json").read_text())


def test_transcript_as_text_equals_a_text_file(server, take, demo_db, tmp_path):
    words = "this is a small family of words we say"
    (tmp_path / "words.txt").write_text(words + "\n")
    files = {"speech": (take.name + ".wav", take.with_suffix(".wav").read_bytes())}
    r = httpx.post(
        f"{server.url}/v1/match", files=files, data={"transcript": words}, timeout=TIMEOUT
    )
    assert r.status_code == 200, r.text
    cli = _cli_match(
        [str(take.with_suffix(".wav")), "words.txt", "--db", str(demo_db), "-o", "cli.bvh"],
        tmp_path,
    )
    assert cli.returncode == 0, cli.stderr
    assert r.content == (tmp_path / "cli.bvh").read_bytes()


def test_decode_field_gives_the_bytes_of_qpg_match_decode(server, take, demo_db, tmp_path):
    from click.testing import CliRunner

    from qpg_cli.cli import main

    speech = {"speech": (take.name + ".wav", take.with_suffix(".wav").read_bytes())}
    for mode in ("vqvae", "hybrid"):  # frames, the default, is the test above
        r = httpx.post(
            f"{server.url}/v1/match", files=speech, data={"decode": mode}, timeout=TIMEOUT
        )
        assert r.status_code == 200, r.text
        out = tmp_path / f"{mode}.bvh"
        args = [take.with_suffix(".wav"), "--db", demo_db, "-o", out, "--decode", mode]
        cli = CliRunner().invoke(main, ["match", *map(str, args)])  # in this process: quick
        assert cli.exit_code == 0, cli.output
        assert r.content == out.read_bytes()
    r = httpx.post(f"{server.url}/v1/match", files=speech, data={"decode": "vae"}, timeout=TIMEOUT)
    assert r.status_code == 400
    assert "decode must be one of vqvae, frames, hybrid, not 'vae'" in r.json()["error"]


def test_bad_input_gets_the_line_qpg_match_prints(server, take, demo_db, tmp_path, monkeypatch):
    from click.testing import CliRunner

    from qpg_cli.cli import main

    wav = take.with_suffix(".wav").read_bytes()
    grid = take.with_suffix(".TextGrid").read_bytes()
    cases = {  # what is uploaded as (speech, transcript): the CLI gets the same files
        "undecodable audio": (("speech.wav", grid), None),
        "empty upload": (("empty.wav", b""), None),
        "transcript of the wrong encoding": (
            ("speech.wav", wav),
            ("words.txt", b"caf\xe9 ol\xe9\n"),
        ),
        "empty transcript": (("speech.wav", wav), ("words.TextGrid", b"")),
    }
    for what, (speech, transcript) in cases.items():
        folder = tmp_path / what.replace(" ", "-")
        folder.mkdir()
        (folder / speech[0]).write_bytes(speech[1])
        args = [speech[0]]
        files = {"speech": speech}
        if transcript is not None:
            (folder / transcript[0]).write_bytes(transcript[1])
            args.append(transcript[0])
            files["transcript"] = transcript
        with monkeypatch.context() as m:  # the CLI in this process: its imports are done
            m.chdir(folder)
            cli = CliRunner().invoke(main, ["match", *args, "--db", str(demo_db), "-o", "o.bvh"])
        assert cli.exit_code == 2, (what, cli.output)
        r = httpx.post(f"{server.url}/v1/match", files=files, timeout=TIMEOUT)
        assert r.status_code == 400, (what, r.text)
        assert r.json()["error"] == cli.stderr.strip(), what
    # a path in the uploaded name never reaches the disk or the message
    r = httpx.post(
        f"{server.url}/v1/match", files={"speech": ("../../x/evil.wav", grid)}, timeout=TIMEOUT
    )
    assert r.status_code == 400
    assert r.json()["error"].startswith("error: evil.wav: cannot be decoded as audio")
    # requests the CLI cannot even express: one line each, 400
    speech = {"speech": ("speech.wav", wav)}
    bad = [
        ({"files": speech, "data": {"speed": "2"}}, "error: unknown option 'speed'"),
        (
            {"files": speech, "data": {"fps": "0"}},
            "error: fps 0 is outside 1 to 1000 frames per second",
        ),
        ({"files": speech, "data": {"seed": "one"}}, "error: seed 'one' is not a whole number"),
        ({"files": speech, "data": {"no_text": "maybe"}}, "error: no_text must be true or false"),
        ({"data": {"seed": "1"}, "files": {"other": ("a", b"a")}}, "error: unknown option 'other'"),
        ({"data": {"seed": "1"}}, "error: the request is not a multipart form"),
        ({"files": {"transcript": ("w.txt", b"hello")}}, "error: no speech recording"),
    ]
    for kwargs, start in bad:
        r = httpx.post(f"{server.url}/v1/match", timeout=TIMEOUT, **kwargs)
        assert r.status_code == 400, (kwargs, r.text)
        assert r.json()["error"].startswith(start), r.json()
        assert "\n" not in r.json()["error"]
    r = httpx.post(f"{server.url}/v1/match?colour=x", files=speech, timeout=TIMEOUT)
    assert r.status_code == 400
    assert r.json()["error"].startswith("error: unknown query parameter 'colour'")
    r = httpx.post(f"{server.url}/v1/match?format=x", files=speech, timeout=TIMEOUT)
    assert r.status_code == 400
    assert r.json()["error"] == "error: unknown output format 'x' (use bvh, npz, vrma)"
    # and it keeps serving
    r = httpx.post(f"{server.url}/v1/match", files=_files(take), timeout=TIMEOUT)
    assert r.status_code == 200 and r.content.startswith(b"HIERARCHY")


def test_formats_and_a_target_upload_give_the_bytes_of_qpg_match(server, take, demo_db, tmp_path):
    """``?format=vrma``: the VRM Animation qpg match writes, as model/gltf-binary; a ``target``
    upload (and ``in_place``): the BVH qpg match --target --in-place writes. (``?format=npz``
    from a BEAT2 database: tests/test_build_beat2.py.)"""
    from click.testing import CliRunner

    from qpg_cli.bvh import write_bvh
    from qpg_cli.cli import main
    from retarget_helpers import mixamo_apose

    wav = take.with_suffix(".wav")
    speech = {"speech": (take.name + ".wav", wav.read_bytes())}
    character = tmp_path / "mixamo.bvh"
    write_bvh(character, mixamo_apose())

    def cli(out: Path, *args: object) -> bytes:
        result = CliRunner().invoke(
            main, ["match", str(wav), "--db", str(demo_db), "-o", str(out), *map(str, args)]
        )  # in this process: quick
        assert result.exit_code == 0, result.output
        return out.read_bytes()

    r = httpx.post(f"{server.url}/v1/match?format=vrma", files=speech, timeout=TIMEOUT)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "model/gltf-binary"
    assert r.headers["content-disposition"] == f'attachment; filename="{take.name}.vrma"'
    assert r.content == cli(tmp_path / "cli.vrma")
    files = {**speech, "target": ("mixamo.bvh", character.read_bytes())}
    r = httpx.post(f"{server.url}/v1/match", files=files, data={"in_place": "1"}, timeout=TIMEOUT)
    assert r.status_code == 200, r.text
    assert r.content == cli(tmp_path / "cli.bvh", "--target", character, "--in-place")
    r = httpx.post(f"{server.url}/v1/match?trace=1", files=files, timeout=TIMEOUT)
    assert r.status_code == 200 and r.json()["trace"]["target"] == "mixamo.bvh"  # as uploaded
    assert r.json()["trace"]["fps"] == 30.0  # the character's
    refused = [  # one line each, 400, in qpg match's words
        ("?format=npz", speech, {}, "error: format=npz: a BEAT2 npz holds SMPL-X motion"),
        ("?format=vrma", files, {}, "error: format=vrma: --target gives a BVH character"),
        ("?format=vrma&trace=1", speech, {}, "error: format=vrma is binary"),
        ("", speech, {"target": "mixamo.bvh"}, "error: the form field 'target' must be a file"),
        ("", {**speech, "target": ("odd.bvh", b"HIERARCHY\n")}, {}, "error: odd.bvh: "),
    ]
    for query, sent, data, start in refused:
        r = httpx.post(f"{server.url}/v1/match{query}", files=sent, data=data, timeout=TIMEOUT)
        assert r.status_code == 400, (query, r.text)
        assert r.json()["error"].startswith(start) and "\n" not in r.json()["error"], r.json()
        assert str(tmp_path) not in r.json()["error"] and "qpg-serve-" not in r.json()["error"]
    # documented: the format parameter, the target as an upload, the binary responses
    spec = httpx.get(f"{server.url}/openapi.json").json()["paths"]["/v1/match"]["post"]
    (format_parameter,) = [p for p in spec["parameters"] if p["name"] == "format"]
    assert format_parameter["in"] == "query"
    assert format_parameter["schema"]["enum"] == ["bvh", "npz", "vrma"]
    body = spec["requestBody"]["content"]["multipart/form-data"]["schema"]["properties"]
    assert body["target"]["format"] == body["joint_map"]["format"] == "binary"
    assert body["in_place"] == {**body["in_place"], "type": "boolean", "default": False}
    assert {"application/octet-stream", "model/gltf-binary"} <= set(
        spec["responses"]["200"]["content"]
    )


def test_too_large_or_too_long_gets_413(server, take, tmp_path):
    noise = np.random.default_rng(0).integers(0, 256, 4 * 2**20, dtype=np.uint8).tobytes()
    r = httpx.post(f"{server.url}/v1/match", files={"speech": ("big.wav", noise)}, timeout=TIMEOUT)
    assert r.status_code == 413
    assert r.json()["error"].startswith("error: the request is over 3 MiB")

    def chunks():  # no Content-Length: the limit holds while the body streams
        yield b'--b\r\nContent-Disposition: form-data; name="speech"; filename="a.wav"\r\n\r\n'
        for _ in range(8):
            yield noise[: 2**19]
        yield b"\r\n--b--\r\n"

    r = httpx.post(
        f"{server.url}/v1/match",
        content=chunks(),
        headers={"content-type": "multipart/form-data; boundary=b"},
        timeout=TIMEOUT,
    )
    assert r.status_code == 413
    # 50 s of speech (the server takes 45 s at most) in 1.6 MB
    wav, sr = sf.read(take.with_suffix(".wav"), dtype="int16")
    long = tmp_path / "long.wav"
    sf.write(long, np.concatenate([wav, wav[: 10 * sr]]), sr, subtype="PCM_16")
    r = httpx.post(
        f"{server.url}/v1/match",
        files={"speech": ("long.wav", long.read_bytes())},
        timeout=TIMEOUT,
    )
    assert r.status_code == 413
    assert r.json()["error"].startswith("error: long.wav: is 50.0 s long, this server takes")
    r = httpx.post(f"{server.url}/v1/match", files=_files(take), timeout=TIMEOUT)
    assert r.status_code == 200


def _start_slow_request(url: str, take: Path) -> tuple[threading.Thread, dict]:
    """Send, from a thread, a request of seconds of work (a plain-text transcript to align and
    the view to compute), and return once the server is running it; ``result["r"]`` is its
    response once the thread has ended."""
    result: dict = {}

    def post() -> None:
        files = {"speech": (take.name + ".wav", take.with_suffix(".wav").read_bytes())}
        data = {"transcript": "a few words to align " * 10}
        result["r"] = httpx.post(f"{url}/v1/match?view=1", files=files, data=data, timeout=TIMEOUT)

    thread = threading.Thread(target=post)
    thread.start()
    deadline = time.monotonic() + 60
    while httpx.get(f"{url}/readyz").json()["running"] == 0:
        assert time.monotonic() < deadline and thread.is_alive(), "the request never ran"
        time.sleep(0.02)
    return thread, result


def test_full_queue_gets_503_with_retry_after(server, take):
    thread, first = _start_slow_request(server.url, take)
    r = httpx.post(f"{server.url}/v1/match", files=_files(take), timeout=TIMEOUT)
    thread.join()
    assert r.status_code == 503
    assert int(r.headers["retry-after"]) >= 1
    assert r.json()["error"].startswith("error: the server is busy")
    assert first["r"].status_code == 200, first["r"].text
    r = httpx.post(f"{server.url}/v1/match", files=_files(take), timeout=TIMEOUT)
    assert r.status_code == 200


def test_view_is_the_forward_kinematics_of_the_bvh(server, take, tmp_path):
    from qpg_cli.bvh import read_bvh
    from qpg_cli.features import UPPER_BODY_JOINTS, joint_positions
    from qpg_cli.transcript import read_transcript

    r = httpx.post(
        f"{server.url}/v1/match?view=1", files=_files(take), data={"fps": "30"}, timeout=TIMEOUT
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert "trace" not in body
    (tmp_path / "out.bvh").write_text(body["bvh"])
    motion = read_bvh(tmp_path / "out.bvh")
    view = body["view"]
    assert view["fps"] == 30 and view["frames"] == motion.num_frames
    assert view["joints"] == motion.skeleton.names
    pos = np.frombuffer(base64.b64decode(view["positions"]), dtype="<i2")
    pos = pos.reshape(view["frames"], len(view["joints"]), 3) / 10.0  # mm -> cm
    expected = joint_positions(motion, joints=UPPER_BODY_JOINTS, hip_centric=True)
    index = [view["joints"].index(n) for n in UPPER_BODY_JOINTS]
    assert view["upper_body"] == index
    np.testing.assert_allclose(pos[:, index], expected, atol=0.051)
    assert np.ptp(pos[:, index], axis=0).max() > 1.0  # the arms move
    words = read_transcript(take.with_suffix(".TextGrid")).words
    assert [w[2] for w in view["words"]] == [w.text for w in words]
    assert view["words"][0][:2] == [round(words[0].start, 4), round(words[0].end, 4)]


def test_info_health_readiness_and_docs(server, demo_db):
    from qpg_cli import __version__
    from qpg_cli.database import database_summary, open_database

    with open_database(demo_db) as db:
        summary = database_summary(db)
    info = httpx.get(f"{server.url}/v1/info").json()
    assert info["qpg_version"] == __version__
    assert {k: info[k] for k in summary} == json.loads(json.dumps(summary))
    assert info["limits"]["max_seconds"] == 45 and info["limits"]["queue"] == 0
    assert httpx.get(f"{server.url}/healthz").json() == {"ok": True}
    ready = httpx.get(f"{server.url}/readyz").json()
    assert ready["ready"] is True and ready["capacity"] == 1
    docs = httpx.get(f"{server.url}/docs")
    assert docs.status_code == 200
    # the API page's scripts and styles come from the server itself, never from a CDN
    assets = re.findall(r'(?:src|href)="([^"]+)"', docs.text)
    assert assets and all(a.startswith("/") for a in assets), assets
    for asset in assets:
        assert httpx.get(f"{server.url}{asset}").status_code == 200, asset
    spec = httpx.get(f"{server.url}/openapi.json").json()
    body = spec["paths"]["/v1/match"]["post"]["requestBody"]["content"]["multipart/form-data"]
    assert {"speech", "transcript", "seed", "fps", "no_audio"} <= set(body["schema"]["properties"])
    r = httpx.get(f"{server.url}/nowhere")
    assert r.status_code == 404 and r.json()["error"] == "error: /nowhere: not found"


def test_page_and_its_assets_come_from_the_package(server):
    r = httpx.get(f"{server.url}/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "default-src 'self'" in r.headers["content-security-policy"]
    html = r.text
    for asset in ("/static/app.js", "/static/style.css"):
        assert asset in html
        a = httpx.get(f"{server.url}{asset}")
        assert a.status_code == 200 and len(a.content) > 1000
    assert "http://" not in html and "https://" not in html  # nothing from elsewhere
    assert "https://" not in httpx.get(f"{server.url}/static/app.js").text
    assert httpx.get(f"{server.url}/static/../serve.py").status_code == 404


def test_page_avatar_modules_are_vendored_in_the_package(server):
    """three.js and three-vrm come from the package through the page's import map (the one
    inline script its Content-Security-Policy allows, by hash), with their licences."""
    import hashlib

    r = httpx.get(f"{server.url}/")
    html = r.text
    script = re.search(r'<script type="importmap">(.*?)</script>', html, re.DOTALL).group(1)
    digest = base64.b64encode(hashlib.sha256(script.encode()).digest()).decode()
    policy = r.headers["content-security-policy"]
    assert f"script-src 'self' 'sha256-{digest}';" in policy
    imports = json.loads(script)["imports"]
    assert set(imports) == {
        "three",
        "three/addons/",
        "@pixiv/three-vrm",
        "@pixiv/three-vrm-animation",
    }
    modules = [u for k, u in imports.items() if not k.endswith("/")]
    modules.append(imports["three/addons/"] + "loaders/GLTFLoader.js")
    modules.append("/static/avatar.js")
    assert "/static/avatar.js" in html
    for url in modules:
        assert url.startswith("/static/")
        a = httpx.get(f"{server.url}{url}")
        assert a.status_code == 200 and a.headers["content-type"].startswith("text/javascript"), url
        # each imports only the import map's modules or files beside it (never a URL)
        found = re.findall(
            r"""(?:^|[;}])\s*import\b[^;'"]*?from\s*["']([^"']+)["']""", a.text, re.M
        )
        local = ("./", "../", "three/addons/")
        assert found and all(spec in imports or spec.startswith(local) for spec in found), url
        assert not re.search(r"""import\(\s*["']""", a.text), url  # no dynamic imports
    for name in ("three", "three-vrm", "three-vrm-animation"):
        licence = httpx.get(f"{server.url}/static/vendor/{name}/LICENSE")
        assert licence.status_code == 200 and "MIT License" in licence.text, name
    readme = httpx.get(f"{server.url}/static/vendor/README.md").text
    assert "three@0.180.0" in readme and "@pixiv/three-vrm@3.5.5" in readme
    for missing in ("vendor", "vendor/../../serve/app.py", "vendor/three/package.json"):
        assert httpx.get(f"{server.url}/static/{missing}").status_code == 404, missing


def test_page_avatar_is_the_vrm_qpg_generates(server):
    from qpg_cli.retarget.avatar import avatar_bytes

    r = httpx.get(f"{server.url}/v1/avatar.vrm")
    assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary"
    assert r.content == avatar_bytes()


def test_retarget_gives_the_bytes_of_qpg_retarget(server, beat_motion, tmp_path, tmp_dir):
    """POST /v1/retarget: the page's VRMA and character BVH, as qpg retarget writes them."""
    from qpg_cli.bvh import write_bvh
    from qpg_cli.retarget import retarget_file
    from retarget_helpers import mixamo_apose

    pytest.importorskip("pygltflib")
    motion, character = tmp_path / "take.bvh", tmp_path / "mixamo.bvh"
    write_bvh(motion, beat_motion)
    write_bvh(character, mixamo_apose())
    url = f"{server.url}/v1/retarget"
    files = {"motion": ("take.bvh", motion.read_bytes())}
    r = httpx.post(url, files=files, data={"format": "vrma"}, timeout=TIMEOUT)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "model/gltf-binary"
    assert r.headers["content-disposition"] == 'inline; filename="take.vrma"'
    cli = subprocess.run(
        [QPG, "retarget", str(motion), "-o", str(tmp_path / "cli.vrma")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert cli.returncode == 0, cli.stderr
    assert r.content == (tmp_path / "cli.vrma").read_bytes()

    files["target"] = ("mixamo.bvh", character.read_bytes())
    r = httpx.post(url, files=files, data={"in_place": "1"}, timeout=TIMEOUT)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/plain")
    retarget_file(motion, out=tmp_path / "out.bvh", target=character, in_place=True)
    assert r.content == (tmp_path / "out.bvh").read_bytes()

    # bad input: one line, in the form's words, naming the files as uploaded
    odd = character.read_text().replace("mixamorig:", "odd_").replace("Hips", "Pelvis")
    cases = [
        ({"motion": ("x.bvh", b"not a bvh")}, {"in_place": "1"}, "error: x.bvh: "),
        (
            {**files, "joint_map": ("map.txt", b"a b c\n")},
            {},
            "error: map.txt: line 1 has 3 words, ",
        ),
        (
            {"motion": files["motion"], "target": ("odd.bvh", odd.encode())},
            {},
            "error: odd.bvh: the target's joints for hips, ",
        ),
        (files, {"format": "vrma"}, "error: a target gives a BVH character, but format=vrma"),
        ({"motion": files["motion"]}, {}, "error: nothing to do: "),
        ({"motion": files["motion"]}, {"format": "fbx"}, "error: format must be bvh or vrma, "),
        ({"motion": files["motion"]}, {"speed": "2"}, "error: unknown form field 'speed' "),
        (
            {"target": files["target"]},
            {"motion": "BVH"},
            "error: the form field 'motion' must be a",
        ),
        ({"speech": ("a.wav", b"RIFF")}, {}, "error: unknown form field 'speech' "),
        ({"target": files["target"]}, {}, "error: no motion in the form "),
    ]
    for sent, data, line in cases:
        r = httpx.post(url, files=sent, data=data, timeout=TIMEOUT)
        assert r.status_code == 400, (line, r.text)
        error = r.json()["error"]
        assert error.startswith(line) and "\n" not in error, (line, error)
        assert str(tmp_dir) not in error  # the server's folders are not shown
    r = httpx.post(url, content=b"HIERARCHY", timeout=TIMEOUT)
    assert r.status_code == 400
    assert "with the BVH as the file field 'motion'" in r.json()["error"]
    folders = _upload_folders(tmp_dir)
    assert len(folders) == 1 and not any(folders[0].iterdir())  # every request's folder is gone


def test_uploads_are_removed_and_nothing_else_is_written(server, take, tmp_dir):
    httpx.post(f"{server.url}/v1/match", files=_files(take), timeout=TIMEOUT)
    httpx.post(f"{server.url}/v1/match", files={"speech": ("x.wav", b"no")}, timeout=TIMEOUT)
    folders = _upload_folders(tmp_dir)
    assert [p.name[:10] for p in folders] == ["qpg-serve-"], folders
    assert not any(folders[0].iterdir())  # every request's folder is gone
    assert [p.name for p in tmp_dir.iterdir()] == [folders[0].name]


def test_a_removed_upload_folder_is_made_anew(server, take, tmp_dir):
    """A periodic temp cleaner that removes the worker's folder costs no request a 500."""
    (old,) = _upload_folders(tmp_dir)
    shutil.rmtree(old)
    r = httpx.post(f"{server.url}/v1/match", files=_files(take), timeout=TIMEOUT)
    assert r.status_code == 200, r.text
    assert r.content.startswith(b"HIERARCHY")
    (new,) = _upload_folders(tmp_dir)  # a new name: the old one may be someone else's by now
    assert new.name.startswith("qpg-serve-") and new != old and not any(new.iterdir())
    assert any(f"the upload folder {old} was removed" in line for line in server.lines)


def _new_lines(server: ServerProcess, start: int, wanted: str, count: int) -> list[str]:
    """The server's log lines after ``start``, once ``count`` of them hold ``wanted`` (or a
    traceback's last line, ``ClientDisconnect``), or after 60 s."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        lines = server.lines[start:]
        if sum(wanted in line or "ClientDisconnect" in line for line in lines) >= count:
            break
        time.sleep(0.05)
    return server.lines[start:]


def test_a_client_leaving_mid_upload_is_one_line_in_the_log(server):
    start = len(server.lines)
    head = b'--b\r\nContent-Disposition: form-data; name="speech"; filename="a.wav"\r\n\r\nRIFF'
    # gone after part of the body
    partial_upload(server.url, body=head, length=100_000).close()
    # a whole form, but the Content-Length promised more; then the client stops sending
    with partial_upload(server.url, body=head + b"\r\n--b--\r\n", length=100_000) as sock:
        sock.shutdown(socket.SHUT_WR)
        sock.settimeout(60)
        sock.recv(1000)  # the server closes the connection
    lines = _new_lines(server, start, "the client left during the upload", 1)
    left = [line for line in lines if "the client left during the upload" in line]
    # the first client always leaves mid-body; the second sent a whole form, which the server may
    # answer (and close) before it reads the missing bytes: one line each at most, never a traceback
    assert 1 <= len(left) <= 2, "\n".join(lines)
    assert "of 100000 bytes received" in left[0]
    assert not any("Traceback" in line or "Exception in ASGI" in line for line in lines), lines
    # and the server goes on, their places in the queue (of none) given back
    state = httpx.get(f"{server.url}/readyz").json()
    assert state["running"] == 0 and state["queued"] == 0
    r = httpx.post(f"{server.url}/v1/match", files={"speech": ("x.wav", b"no")}, timeout=TIMEOUT)
    assert r.status_code == 400 and "cannot be decoded as audio" in r.json()["error"]


def test_binds_to_loopback_by_default_and_says_so(server):
    assert any("http://127.0.0.1:" in line for line in server.lines)
    assert any("loopback" in line for line in server.lines)


def test_port_in_use_or_missing_database_is_one_line(server, demo_db, tmp_path):
    port = server.url.rsplit(":", 1)[1]
    r = subprocess.run(
        [QPG, "serve", "--db", str(demo_db), "--port", port],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 2
    assert r.stderr.startswith(f"error: cannot listen on 127.0.0.1:{port}: ")
    assert len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run(
        [QPG, "serve", "--db", str(tmp_path / "none.h5")], capture_output=True, text=True
    )
    assert r.returncode == 2 and r.stderr.startswith("error: ")
    assert "none.h5" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_sigterm_lets_the_request_in_flight_finish_then_exits_0(demo_db, take, tmp_path):
    proc = ServerProcess(["--db", str(demo_db)], env={"TMPDIR": str(tmp_path)})
    thread, result = _start_slow_request(proc.url, take)
    proc.proc.send_signal(signal.SIGTERM)
    thread.join()
    assert proc.wait() == 0, proc.log()
    assert result["r"].status_code == 200, result["r"].text
    assert result["r"].json()["bvh"].startswith("HIERARCHY")
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"{proc.url}/healthz")
    assert list(tmp_path.iterdir()) == []  # the upload folder went with the worker
    assert proc.lines[-1] == "qpg serve: stopped"


def test_sigterm_with_a_stalled_upload_exits_0_after_the_shutdown_timeout(demo_db, tmp_path):
    proc = ServerProcess(
        ["--db", str(demo_db), "--shutdown-timeout", "2"], env={"TMPDIR": str(tmp_path)}
    )
    head = b'--b\r\nContent-Disposition: form-data; name="speech"; filename="a.wav"\r\n\r\nRIFF'
    with partial_upload(proc.url, body=head, length=100_000) as sock:  # and then nothing more
        deadline = time.monotonic() + 60
        while httpx.get(f"{proc.url}/readyz").json()["queued"] == 0:
            assert time.monotonic() < deadline, "the upload was never admitted"
            time.sleep(0.02)
        proc.proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=120) == 0, proc.log()  # not once the client leaves: never
        sock.settimeout(60)
        answer = b""
        while chunk := sock.recv(4096):  # up to the server's close
            answer += chunk
    assert answer.startswith(b"HTTP/1.1 503 "), answer
    assert b"the server stopped before this request was done" in answer
    assert not any("Traceback" in line for line in proc.lines), proc.log()
    closed = [line for line in proc.lines if "when the shutdown timeout ended" in line]
    assert len(closed) == 1, proc.log()
    assert proc.lines[-1] == "qpg serve: stopped"
    assert list(tmp_path.iterdir()) == []  # the upload went with the worker


def test_bad_port_or_limits_are_one_line_before_the_database_is_looked_for(tmp_path):
    from click.testing import CliRunner

    from qpg_cli.cli import main

    cases = {
        ("--port", "99999"): "error: port 99999 is outside 0 to 65535",
        ("--port", "-1"): "error: port -1 is outside 0 to 65535",
        ("--max-seconds", "nan"): "error: max_seconds nan is not a finite number above 0",
        ("--max-upload-mb", "nan"): "error: max_upload_mb nan is not a finite number above 0",
        ("--max-upload-mb", "inf"): "error: max_upload_mb inf is not a finite number above 0",
        ("--shutdown-timeout", "nan"): "error: shutdown_timeout nan is not a finite number",
        ("--shutdown-timeout", "-1"): "error: shutdown_timeout -1 is not a finite number",
    }
    for option, start in cases.items():
        r = CliRunner().invoke(main, ["serve", "--db", str(tmp_path / "none.h5"), *option])
        assert r.exit_code == 2, (option, r.output)
        assert r.stderr.startswith(start), (option, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_settings_in_the_environment_are_checked_too(monkeypatch, tmp_path):
    """The workers' settings (``QPG_SERVE_SETTINGS``) pass the same checks as the options."""
    from qpg_cli.errors import InputError
    from qpg_cli.serve import SETTINGS_ENV, app_from_environment

    good = {"db": str(tmp_path / "x.h5"), "max_seconds": 45.0, "max_upload_mb": 3.0}
    for bad in ({"max_seconds": float("nan")}, {"max_upload_mb": float("inf")}, {"queue": -1}):
        settings = {**good, "queue": 0, "warm_up": False, **bad}
        monkeypatch.setenv(SETTINGS_ENV, json.dumps(settings))  # NaN, Infinity: as json writes
        with pytest.raises(InputError, match=f"^{next(iter(bad))} "):
            app_from_environment()


def test_replicas_and_workers_give_identical_bvh(server, demo_db, take):
    """The load-balancing example: a second server with two workers on another port answers
    every request with the same bytes as the first (no state between requests)."""
    other = ServerProcess(["--db", str(demo_db), "--workers", "2"])
    try:
        expected = httpx.post(
            f"{server.url}/v1/match", files=_files(take), data={"seed": "5"}, timeout=TIMEOUT
        ).content
        answers: list[bytes] = []

        def post() -> None:
            r = httpx.post(
                f"{other.url}/v1/match", files=_files(take), data={"seed": "5"}, timeout=TIMEOUT
            )
            answers.append(r.content)

        threads = [threading.Thread(target=post) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert expected.startswith(b"HIERARCHY")
        assert answers == [expected] * 4
        assert any("2 workers" in line for line in other.lines)
    finally:
        assert other.stop() == 0, other.log()


def test_serve_help_names_the_options():
    r = subprocess.run([QPG, "serve", "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0
    options = ("--db", "--host", "--port", "--workers", "--max-seconds", "--max-upload-mb")
    for option in (*options, "--shutdown-timeout"):
        assert option in r.stdout
