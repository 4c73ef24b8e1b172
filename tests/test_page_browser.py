"""``qpg serve``'s page in a real browser: headless Debian Chromium driven through selenium.

Skipped, saying why, where Chromium or its driver is not installed (``.ci/run`` installs Debian's
``chromium`` and ``chromium-driver`` first when it runs as root). WebGL (the avatar view) runs on
Chromium's software renderer, SwiftShader. The screenshots are saved as ``out/serve-page.png``
and ``out/avatar-page.png`` (the avatar mid-gesture; docs/avatar-page.png is a copy of one).
"""

from __future__ import annotations

import base64
import hashlib
import json
import shutil
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from serve_helpers import ServerProcess

pytestmark = pytest.mark.slow

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
SCREENSHOT = Path(__file__).resolve().parents[1] / "out" / "serve-page.png"
AVATAR_SCREENSHOT = SCREENSHOT.with_name("avatar-page.png")

#: The flags this machine's Chromium needs to run headless, offline and quietly.
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",  # WebGL on the CPU: the avatar view
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1100,1300",
)


@pytest.fixture(scope="module")
def server(demo_db):
    """One ``qpg serve`` for the module's tests."""
    proc = ServerProcess(["--db", str(demo_db)])
    yield proc
    assert proc.stop() == 0, proc.log()


@pytest.fixture
def browser(tmp_path: Path):
    """A headless Chromium with a fresh profile; its console log is kept."""
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.exists()]
    if missing:
        pytest.skip(
            f"{' and '.join(missing)} not found: install Debian's chromium and chromium-driver "
            "(apt-get install chromium chromium-driver; .ci/run does so as root)"
        )
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tempfile.mkdtemp(prefix='profile-', dir=tmp_path)}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=options, service=Service(str(CHROMEDRIVER)))
    driver.set_script_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()


def _wait(driver, condition: str, timeout: float) -> object:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = driver.execute_script(f"return {condition}")
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"{condition} not true after {timeout} s")


_SAMPLE = """
const audio = document.getElementById('audio');
const canvas = document.getElementById('view');
return {t: audio.currentTime, frame: window.qpg.frame, pose: window.qpg.pose,
        word: document.getElementById('word').textContent.trim(),
        pixels: canvas.toDataURL('image/png'), paused: audio.paused};
"""


def test_page_plays_gestures_in_step_with_the_speech(browser, server, demo_corpus):
    from selenium.webdriver.common.by import By

    from qpg_cli.transcript import read_transcript

    take = sorted(demo_corpus.glob("*/*.wav"))[0].with_suffix("")
    words = {w.text for w in read_transcript(take.with_suffix(".TextGrid")).words}
    browser.get(server.url + "/")
    _wait(browser, "document.getElementById('db').textContent.includes('database')", 30)
    browser.find_element(By.ID, "speech").send_keys(str(take.with_suffix(".wav")))
    browser.find_element(By.ID, "transcript-file").send_keys(str(take.with_suffix(".TextGrid")))
    browser.find_element(By.ID, "generate").click()
    status = _wait(browser, "['ready', 'error'].includes(qpg.status) && qpg.status", 300)
    assert status == "ready", browser.execute_script("return qpg.error")
    assert browser.find_element(By.ID, "download-bvh").get_attribute("href").startswith("blob:")
    fps = 60  # the page's default frame rate

    browser.find_element(By.ID, "show-stick").click()  # the avatar is the default view
    browser.find_element(By.ID, "play").click()
    samples = []
    for _ in range(12):
        time.sleep(0.3)
        samples.append(browser.execute_script(_SAMPLE))
    assert not samples[-1]["paused"]
    assert samples[-1]["t"] > samples[0]["t"] + 1.5, "the audio clock did not advance"
    for s in samples:  # the frame drawn follows the audio clock (within two frame ticks)
        assert abs(s["frame"] - s["t"] * fps) <= 0.1 * fps + 2, s["t"]
    assert len({s["pose"] for s in samples}) >= 6, "the drawn pose did not change"
    digests = {hashlib.sha256(s["pixels"].encode()).hexdigest() for s in samples}
    assert len(digests) >= 6, "the canvas did not change"
    assert {s["word"] for s in samples} & words, "no word of the transcript was shown"

    # scrubbing moves the clock and the pose with it
    browser.find_element(By.ID, "play").click()  # pause
    before = browser.execute_script(_SAMPLE)
    browser.execute_script(
        "const s = document.getElementById('scrub'); s.value = 750;"
        "s.dispatchEvent(new Event('input')); s.dispatchEvent(new Event('change'));"
    )
    _wait(browser, "document.getElementById('audio').currentTime > 25", 10)
    after = _wait(browser, f"qpg.frame > {25 * fps} && qpg", 10)
    assert after["pose"] != before["pose"]

    SCREENSHOT.parent.mkdir(exist_ok=True)
    browser.save_screenshot(str(SCREENSHOT))
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert errors == [], errors

    # an error from the server is shown as its one line
    browser.find_element(By.ID, "speech").send_keys(str(take.with_suffix(".TextGrid")))
    browser.find_element(By.ID, "generate").click()
    _wait(browser, "qpg.status === 'error'", 120)
    shown = browser.find_element(By.ID, "error")
    assert shown.is_displayed()
    assert shown.text.startswith(f"error: {take.name}.TextGrid: cannot be decoded as audio")
    # the only console entry is the network's note of the 400 itself
    logged = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert all("400" in e["message"] for e in logged), logged

    # the speaker picker lists the database's speakers and searches only the chosen one's
    from selenium.webdriver.support.ui import Select

    picker = Select(browser.find_element(By.ID, "speaker"))
    speakers = [s["speaker"] for s in httpx.get(f"{server.url}/v1/info").json()["speakers"]]
    assert [o.get_attribute("value") for o in picker.options] == ["", *map(str, speakers)]
    browser.find_element(By.CSS_SELECTOR, "details summary").click()  # open the options
    picker.select_by_value(str(speakers[-1]))
    browser.find_element(By.ID, "speech").send_keys(str(take.with_suffix(".wav")))
    browser.find_element(By.ID, "generate").click()
    status = _wait(browser, "['ready', 'error'].includes(qpg.status) && qpg.status", 300)
    assert status == "ready", browser.execute_script("return qpg.error")
    trace = browser.execute_script("return qpg.trace")  # what "download trace" saves
    assert trace["speaker"] == speakers[-1]
    assert {step["speaker"] for step in trace["steps"]} == {speakers[-1]}

    # the API page renders from the bundled Swagger UI (this machine's network is closed:
    # a CDN script would not load)
    browser.get(server.url + "/docs")
    title = _wait(browser, "document.querySelector('.swagger-ui .info .title')", 30)
    assert "qpg" in title.text


_BLOB = """
const [id, done] = arguments;
fetch(document.getElementById(id).href)
  .then((r) => r.arrayBuffer())
  .then((b) => {
    let s = "";
    for (const x of new Uint8Array(b)) s += String.fromCharCode(x);
    done(btoa(s));
  })
  .catch((e) => done("error: " + e));
"""

#: Bones whose rest pose on the BEAT skeleton already is the VRM T-pose: their world rotation on
#: the avatar is the BVH joint's itself (tests/test_vrma.py); the fingers' differs by a constant.
_AS_IN_THE_BVH = ["hips", "spine", "chest", "upperChest", "neck", "head"] + [
    f"{s}{p}"
    for s in ("left", "right")
    for p in ("Shoulder", "UpperArm", "LowerArm", "Hand", "UpperLeg", "LowerLeg", "Foot")
]

#: Stated tolerances: the avatar's normalized local rotations against the .vrma's keys (unit
#: quaternion components, float32 both sides), and its world rotations against the BVH's.
QUATERNION_TOLERANCE = 1e-5
DEGREES_TOLERANCE = 0.1


def _blob(browser, link: str) -> bytes:
    text = browser.execute_async_script(_BLOB, link)
    assert not text.startswith("error:"), text
    return base64.b64decode(text)


def _quaternions(values: dict) -> dict[str, np.ndarray]:
    return {name: np.array(q, dtype=np.float64) for name, q in values.items()}


def _closest(q: np.ndarray, ref: np.ndarray) -> float:
    """Largest component difference of two unit quaternions, for the nearer of ±q."""
    return float(min(np.abs(q - ref).max(), np.abs(q + ref).max()))


def test_avatar_plays_the_vrma_qpg_writes_with_the_bvhs_rotations(
    browser, server, demo_corpus, tmp_path
):
    """A .vrma written by qpg (the page's match, through POST /v1/retarget) played by
    three-vrm-animation on the default avatar: its normalized bones at sampled times are the
    file's keys and the BVH's rotations; a dropped VRM plays it too; the stick figure is the
    other view; a character BVH gives the retargeted download."""
    gl = pytest.importorskip("pygltflib")
    import soundfile as sf
    from selenium.webdriver.common.by import By

    from qpg_cli.bvh import read_bvh, write_bvh
    from qpg_cli.features import joint_positions, local_rotations
    from qpg_cli.inertialize import quat_to_matrix
    from qpg_cli.kinematics import forward_kinematics_rotations
    from qpg_cli.retarget import humanoid_map, retarget_file, write_vrma
    from qpg_cli.rotations import rotation_angle
    from retarget_helpers import mixamo_apose

    take = sorted(demo_corpus.glob("*/*.wav"))[0]
    voice, rate = sf.read(take)
    speech = tmp_path / "short.wav"  # a short take keeps the test quick
    sf.write(speech, voice[: 6 * rate], rate)
    character = tmp_path / "mixamo.bvh"
    write_bvh(character, mixamo_apose())

    browser.get(server.url + "/")
    _wait(browser, "qpg.avatar && qpg.avatar.status === 'ready'", 60)
    assert browser.execute_script("return qpg.avatar.name") == "default"
    browser.find_element(By.ID, "speech").send_keys(str(speech))
    browser.find_element(By.CSS_SELECTOR, "details summary").click()
    browser.find_element(By.ID, "character").send_keys(str(character))
    browser.find_element(By.ID, "generate").click()
    status = _wait(browser, "['ready', 'error'].includes(qpg.status) && qpg.status", 300)
    assert status == "ready", browser.execute_script("return qpg.error")
    _wait(browser, "qpg.avatar.animation !== 'none' && qpg.avatar.animation", 60)
    assert browser.execute_script("return [qpg.avatar.animation, qpg.error]") == ["ready", ""]
    # the avatar is the view shown; the stick figure is the other
    assert browser.execute_script("return qpg.view") == "avatar"
    assert browser.find_element(By.ID, "avatar-view").is_displayed()
    assert not browser.find_element(By.ID, "view").is_displayed()

    # the downloads: the BVH, its VRMA (the bytes write_vrma gives) and the character's BVH
    bvh = tmp_path / "short.bvh"
    bvh.write_bytes(_blob(browser, "download-bvh"))
    motion = read_bvh(bvh)
    vrma = _blob(browser, "download-vrma")
    assert vrma == write_vrma(tmp_path / "expected.vrma", motion).read_bytes()
    assert browser.find_element(By.ID, "download-vrma").get_attribute("download") == "short.vrma"
    link = _wait(browser, "!document.getElementById('download-character').hidden", 60)
    assert link
    retarget_file(bvh, out=tmp_path / "on-mixamo.bvh", target=character)
    assert _blob(browser, "download-character") == (tmp_path / "on-mixamo.bvh").read_bytes()

    # the .vrma's keys, and the avatar's humanoid hierarchy (its parents, by bone)
    gltf = gl.GLTF2.load_binary(str(tmp_path / "expected.vrma"))
    blob = gltf.binary_blob()
    anim = gltf.animations[0]
    keys = {}
    for channel in anim.channels:
        if channel.target.path != "rotation":
            continue
        acc = gltf.accessors[anim.samplers[channel.sampler].output]
        offset = gltf.bufferViews[acc.bufferView].byteOffset
        raw = np.frombuffer(blob, "<f4", count=4 * acc.count, offset=offset)
        keys[gltf.nodes[channel.target.node].name] = raw.reshape(-1, 4).astype(np.float64)
    (tmp_path / "avatar.vrm").write_bytes(httpx.get(f"{server.url}/v1/avatar.vrm").content)
    avatar = gl.GLTF2.load_binary(str(tmp_path / "avatar.vrm"))
    humans = json.loads(avatar.gltf_to_json())["extensions"]["VRMC_vrm"]["humanoid"]["humanBones"]
    bone_of = {v["node"]: b for b, v in humans.items()}
    parent_of = {bone_of[c]: bone_of[i] for i, n in enumerate(avatar.nodes) for c in n.children}
    assert set(keys) == set(humans)

    fps = 60  # the page's default frame rate: one key per frame
    smap = humanoid_map(motion.skeleton)
    bvh_world = forward_kinematics_rotations(
        parents=motion.skeleton.parents, rotations=local_rotations(motion)
    )
    wrists = joint_positions(motion, joints=("LeftHand", "RightHand"), hip_centric=True)
    # sampled frames: every third one is a time the audio clock holds exactly (Chromium
    # keeps it in whole microseconds), so the avatar is drawn at the key itself
    gesture = 3 * (int(np.argmax(wrists[:, :, 1].max(1))) // 3)  # a hand highest
    frames = sorted({0, 36, 102, 150, 204, 261, 312, gesture, 3 * ((motion.num_frames - 1) // 3)})

    def pose_at(frame: int) -> dict:
        t = frame / fps
        browser.execute_script(f"document.getElementById('audio').currentTime = {t!r}")
        return _wait(browser, f"Math.abs(qpg.avatar.time - {t!r}) < 1e-9 && qpg.avatar.pose()", 10)

    local_error = raw_error = 0.0
    world_error: dict[str, float] = {}
    offsets: dict[str, list[np.ndarray]] = {}
    poses = {}
    for frame in frames:
        pose = pose_at(frame)
        poses[frame] = pose
        normalized = _quaternions(pose["normalized"])
        raw = _quaternions(pose["raw"])
        assert set(normalized) == set(keys)
        world: dict[str, np.ndarray] = {}
        for bone in sorted(humans, key=lambda b: humans[b]["node"]):  # parents first
            q = normalized[bone]
            local_error = max(local_error, _closest(q, keys[bone][frame]))
            raw_error = max(raw_error, _closest(raw[bone], q))
            m = quat_to_matrix(q[[3, 0, 1, 2]] / np.linalg.norm(q))
            world[bone] = world[parent_of[bone]] @ m if bone in parent_of else m
            expected = bvh_world[frame, smap.bones[bone]]
            offsets.setdefault(bone, []).append(expected.T @ world[bone])
            if bone in _AS_IN_THE_BVH:
                error = float(rotation_angle(world[bone], expected))
                world_error[bone] = max(world_error.get(bone, 0.0), error)
    assert local_error < QUATERNION_TOLERANCE, local_error
    assert raw_error < QUATERNION_TOLERANCE, raw_error  # identity rests: the avatar's own bones
    assert max(world_error.values()) < DEGREES_TOLERANCE, world_error
    for bone, offset in offsets.items():  # the fingers: the BVH's rotation and a constant
        spread = rotation_angle(np.stack(offset), offset[0]).max()
        assert spread < DEGREES_TOLERANCE, (bone, spread)
    print(
        f"avatar against the .vrma: {local_error:.2e} (quaternion components); against the "
        f"BVH: {max(world_error.values()):.2e} deg (world rotations), {len(frames)} frames"
    )

    # mid-gesture: the avatar drawn (its pixels), and saved as a screenshot
    pose_at(gesture)
    drawn = browser.execute_script("return qpg.avatar.pixels()")
    assert drawn["drawn"] > 0.05, drawn  # the body covers part of the view
    view = browser.find_element(By.ID, "avatar-view")
    view.screenshot(str(tmp_path / "avatar-page.png"))
    AVATAR_SCREENSHOT.parent.mkdir(exist_ok=True)
    shutil.copyfile(tmp_path / "avatar-page.png", AVATAR_SCREENSHOT)
    pose_at(0)
    assert browser.execute_script("return qpg.avatar.pixels()")["checksum"] != drawn["checksum"]
    # no errors and no warnings (three.js and three-vrm warn on the console), but SwiftShader's
    # notes on the pixels read back just now
    logged = browser.get_log("browser")
    errors = [e for e in logged if e["level"] in ("SEVERE", "WARNING")]
    assert [e for e in errors if "GL Driver Message" not in e["message"]] == [], errors

    # the stick figure is the other view, and back
    browser.find_element(By.ID, "show-stick").click()
    assert browser.find_element(By.ID, "view").is_displayed()
    assert not browser.find_element(By.ID, "avatar-view").is_displayed()
    browser.find_element(By.ID, "show-avatar").click()
    assert browser.find_element(By.ID, "avatar-view").is_displayed()

    # a VRM the user gives plays the same motion (here: the default avatar's bytes, renamed)
    browser.find_element(By.ID, "avatar-file").send_keys(str(tmp_path / "avatar.vrm"))
    _wait(browser, "qpg.avatar.name === 'avatar.vrm' && qpg.avatar.animation === 'ready'", 30)
    again = pose_at(gesture)
    for bone, q in _quaternions(again["normalized"]).items():
        assert _closest(q, np.array(poses[gesture]["normalized"][bone])) < 1e-6, bone
    # a file that is no VRM avatar is one line; the avatar shown stays
    junk = tmp_path / "junk.vrm"
    junk.write_bytes(b"not a glTF file")
    browser.find_element(By.ID, "avatar-file").send_keys(str(junk))
    error = _wait(browser, "qpg.avatar.error", 30)
    assert error.startswith("junk.vrm: cannot be loaded as a VRM avatar"), error
    assert browser.execute_script("return qpg.avatar.name") == "avatar.vrm"
