"""``qpg serve``'s page in a real browser: headless Debian Chromium driven through selenium.

Skipped, saying why, where Chromium or its driver is not installed (``.ci/run`` installs Debian's
``chromium`` and ``chromium-driver`` first when it runs as root). The screenshot is saved as
``out/serve-page.png``.
"""

from __future__ import annotations

import hashlib
import tempfile
import time
from pathlib import Path

import httpx
import pytest

from serve_helpers import ServerProcess

pytestmark = pytest.mark.slow

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
SCREENSHOT = Path(__file__).resolve().parents[1] / "out" / "serve-page.png"

#: The flags this machine's Chromium needs to run headless, offline and quietly.
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1100,1300",
)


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


def test_page_plays_gestures_in_step_with_the_speech(browser, demo_db, demo_corpus):
    from selenium.webdriver.common.by import By

    from qpg_cli.transcript import read_transcript

    take = sorted(demo_corpus.glob("*/*.wav"))[0].with_suffix("")
    words = {w.text for w in read_transcript(take.with_suffix(".TextGrid")).words}
    server = ServerProcess(["--db", str(demo_db)])
    try:
        browser.get(server.url + "/")
        _wait(browser, "document.getElementById('db').textContent.includes('database')", 30)
        browser.find_element(By.ID, "speech").send_keys(str(take.with_suffix(".wav")))
        browser.find_element(By.ID, "transcript-file").send_keys(str(take.with_suffix(".TextGrid")))
        browser.find_element(By.ID, "generate").click()
        status = _wait(browser, "['ready', 'error'].includes(qpg.status) && qpg.status", 300)
        assert status == "ready", browser.execute_script("return qpg.error")
        assert browser.find_element(By.ID, "download-bvh").get_attribute("href").startswith("blob:")
        fps = 60  # the page's default frame rate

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
    finally:
        assert server.stop() == 0, server.log()
