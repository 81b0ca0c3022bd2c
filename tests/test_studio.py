"""The web studio (GET /) in a real browser: headless Chromium (Debian's `chromium` and
`chromium-driver`, driven by selenium) against `pmg serve` on the tiny bundle with an
API key on.

The page loads without the key and shows the 401 of `GET /v1/model` clearly; with the
key entered it connects, adds keyframes from the training poses (one moved and
turned), generates, and receives every stage over SSE before `done`. Then the canvas
must show the figure (more than one colour, and the stage colour, where its joints
project), the JSON and request downloads must hold what the page shows, a saved
request must load back, BVH and GLB must download (or show the server's refusal), and
the console must have no error. A screenshot goes to
target/studio.png.

Run by scripts/test.sh after the Rust build (PMG_BIN may name the binary; ORT_DYLIB_PATH
must be set). Without Chromium the test is skipped, or fails when PMG_REQUIRE_BROWSER=1
(scripts/test.sh sets it, after installing chromium and chromium-driver).
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from pmg.motion import PARENTS

sys.path.insert(0, str(Path(__file__).resolve().parent))  # serving, next to this file
from serving import serve  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BUNDLE = Path(os.environ.get("PMG_STUDIO_BUNDLE", ROOT / "models" / "bundles" / "tiny"))
SCREENSHOT = Path(os.environ.get("PMG_STUDIO_SCREENSHOT", ROOT / "target" / "studio.png"))
KEY = "studio-test-key-1"
FRAMES = 60
STAGES = 3


def _browser_paths() -> tuple[str, str]:
    """Chromium and its WebDriver, or skip (fail under PMG_REQUIRE_BROWSER=1)."""
    chromium = next((p for p in map(shutil.which, ("chromium", "chromium-browser")) if p), None)
    driver = shutil.which("chromedriver") or next(
        (p for p in ("/usr/lib/chromium/chromedriver", "/usr/bin/chromedriver") if Path(p).exists()), None)
    missing = [name for name, path in (("chromium", chromium), ("chromedriver", driver)) if not path]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium (Python)")
    if missing:
        why = f"{', '.join(missing)} not found: apt-get install chromium chromium-driver; pip install -e models"
        if os.environ.get("PMG_REQUIRE_BROWSER") == "1":
            pytest.fail(why)
        pytest.skip(why)
    return chromium, driver


def _get(url: str, key: str | None = None) -> tuple[int, dict[str, str], bytes]:
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {key}"} if key else {})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


@pytest.fixture(scope="module")
def server():
    if not (BUNDLE / "manifest.json").is_file():
        pytest.fail(f"no bundle at {BUNDLE}")
    with serve(BUNDLE, env={"PMG_API_KEY": KEY}) as base:
        yield base


@pytest.fixture(scope="module")
def downloads():
    with tempfile.TemporaryDirectory(prefix="pmg-studio-dl-") as d:
        yield Path(d)


@pytest.fixture(scope="module")
def browser(downloads):
    chromium, driver_path = _browser_paths()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="pmg-studio-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in (
        # this machine has no network but the loopback: without these, Chromium's own
        # connections (updates, sync, QUIC probes) fail and slow everything down
        "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--disable-quic",
        "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
        # WebGL without a GPU: ANGLE on SwiftShader, the CPU renderer
        "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
        "--window-size=1400,900", "--force-device-scale-factor=1", f"--user-data-dir={profile}",
    ):
        options.add_argument(arg)
    options.add_experimental_option("prefs", {
        "download.default_directory": str(downloads),
        "download.prompt_for_download": False,
    })
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    d = webdriver.Chrome(options=options, service=Service(driver_path))
    d.set_script_timeout(30)
    yield d
    d.quit()
    shutil.rmtree(profile, ignore_errors=True)


def _wait(what: str, cond, timeout: float = 60.0, poll: float = 0.05):
    deadline = time.time() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.time() > deadline:
            pytest.fail(f"not within {timeout:.0f} s: {what}")
        time.sleep(poll)


def _severe(entries: list[dict]) -> list[dict]:
    return [e for e in entries if e.get("level") == "SEVERE"]


def _wait_file(path: Path, timeout: float = 20.0) -> bytes:
    _wait(f"the download {path.name}", lambda: path.is_file() and path.stat().st_size > 0, timeout)
    time.sleep(0.2)  # Chromium renames the .crdownload when it is complete
    return path.read_bytes()


def _bones(joints: list[list[float]]) -> list[float]:
    return [float(np.linalg.norm(np.subtract(joints[j], joints[PARENTS[j]]))) for j in range(1, 22)]


def _drag(d, canvas, at: dict, steps: list[tuple[int, int]]) -> None:
    """A mouse drag on the canvas from `at` (CSS pixels from its top left)."""
    from selenium.webdriver.common.action_chains import ActionChains

    r = canvas.rect  # move_to_element_with_offset counts from the element's centre
    chain = ActionChains(d).move_to_element_with_offset(
        canvas, int(at["x"] - r["width"] / 2), int(at["y"] - r["height"] / 2)).click_and_hold()
    for dx, dy in steps:
        chain = chain.move_by_offset(dx, dy)
    chain.release().perform()


def test_the_page_needs_no_key_but_the_api_does(server):
    status, headers, body = _get(server + "/")
    assert status == 200 and headers["content-type"].startswith("text/html"), (status, headers)
    assert b"studio/studio.js" in body and b"importmap" in body
    for name, kind in [("studio.js", "text/javascript"), ("three.module.js", "text/javascript"),
                       ("three.core.js", "text/javascript"), ("studio.css", "text/css"),
                       ("poses.json", "application/json")]:
        status, headers, body = _get(f"{server}/studio/{name}")
        assert status == 200 and headers["content-type"].startswith(kind), (name, status, headers)
        assert headers.get("etag") and body, name
    poses = json.loads(_get(server + "/studio/poses.json")[2])
    assert len(poses) >= 10 and all(len(p["joints"]) == 22 for p in poses)
    assert _get(server + "/studio/nope.js")[0] == 404
    status, _, body = _get(server + "/v1/model")
    assert status == 401, body
    assert _get(server + "/v1/model", KEY)[0] == 200


def test_studio_generates_streams_the_stages_and_draws_the_figure(server, browser, downloads):
    from PIL import Image
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import Select

    d = browser
    by_id = lambda i: d.find_element(By.ID, i)  # noqa: E731
    js = d.execute_script

    # 1. Without the key: the page loads, and says clearly that the API wants one.
    d.get(server + "/")
    _wait("the 401 message", lambda: by_id("key-message").is_displayed() and "401" in by_id("key-message").text)
    assert "API key" in by_id("key-message").text
    assert "not connected" in by_id("model-info").text
    expected = _severe(d.get_log("browser"))
    # the one error of this step is the refused GET v1/model itself
    assert expected and all("/v1/model" in e["message"] and "401" in e["message"] for e in expected), expected

    # 2. With the key.
    by_id("apikey").send_keys(KEY)
    by_id("connect").click()
    model = json.loads(_get(server + "/v1/model", KEY)[2])
    _wait("connected", lambda: by_id("model-info").text.startswith(model["model_id"]))
    assert js("return localStorage.getItem('pmg.apiKey')") == KEY

    text = by_id("text")
    text.clear()
    text.send_keys("a person walks forward and raises both hands")
    frames = by_id("frames")
    frames.clear()
    frames.send_keys(str(FRAMES))
    stages = by_id("stages")
    stages.send_keys(str(STAGES))
    by_id("seed").send_keys("11")

    # 3. Keyframes from the training poses: frame 0, and the last frame moved and turned.
    poses = Select(by_id("pose-source"))
    names = [o.text for o in poses.options]
    assert len(names) >= 11 and "the result, at this frame" in names, names
    poses.select_by_visible_text("pose: walk, left foot forward")
    by_id("add-keyframe").click()
    # joint-level editing: drag the right elbow's gizmo; the forearm turns about the elbow's
    # parent, the shoulder, so the elbow and the wrist move and every bone keeps its length
    before = js("return studio.buildRequest()")["keyframes"][0]["joints"]
    Select(by_id("kf-joint")).select_by_value("19")
    _drag(d, by_id("canvas"), js("return studio.screenOf(studio.gizmoAt())"), [(20, -20)] * 3)
    after = js("return studio.buildRequest()")["keyframes"][0]["joints"]
    moved = [j for j in range(22) if max(abs(a - b) for a, b in zip(before[j], after[j])) > 1e-3]
    assert moved == [19, 21], moved
    assert max(abs(x - y) for x, y in zip(_bones(before), _bones(after))) < 1e-3
    Select(by_id("kf-joint")).select_by_value("0")
    js(f"studio.seek({FRAMES - 1})")
    poses.select_by_visible_text("pose: both hands raised")
    by_id("add-keyframe").click()
    for field, value in (("kf-z", "1.5"), ("kf-x", "0.25")):
        by_id(field).clear()
        by_id(field).send_keys(value)
    js("const h = document.getElementById('kf-heading'); h.value = '30'; h.dispatchEvent(new Event('input'));")
    request = js("return studio.buildRequest()")
    assert [k["frame"] for k in request["keyframes"]] == [0, FRAMES - 1]
    pelvis = request["keyframes"][1]["joints"][0]
    assert abs(pelvis[0] - 0.25) < 1e-3 and abs(pelvis[2] - 1.5) < 1e-3, pelvis
    assert request["stages"] == STAGES and request["seed"] == 11 and request["frames"] == FRAMES

    # 4. Generate: every stage arrives as its own event, in order, then done.
    by_id("generate").click()
    _wait("the done (or error) state", lambda: by_id("status").get_attribute("data-state") in ("done", "error"), 180)
    status = by_id("status")
    assert status.get_attribute("data-state") == "done", status.text
    assert f"all {STAGES} stages received" in status.text, status.text
    events = js("return studio.state.events")
    assert [e["event"] for e in events] == ["stage"] * STAGES + ["done"], events
    assert [e["stage"] for e in events[:-1]] == list(range(1, STAGES + 1)), events
    assert all(e["stages"] == STAGES and e["frames"] > 0 for e in events[:-1]), events
    assert sum(e["frames"] for e in events[:-1]) == FRAMES - 2, events  # all but the two keyframes
    assert int(status.get_attribute("data-stage")) == STAGES

    # 5. The figure on the canvas, paused mid-motion, no keyframe in edit (Esc).
    d.find_element(By.TAG_NAME, "body").send_keys(Keys.ESCAPE)
    assert not by_id("keyframe-editor").is_displayed()
    js("studio.pause(); studio.seek(arguments[0]); document.getElementById('status').scrollIntoView({block: 'center'})",
       FRAMES // 2)
    time.sleep(0.5)
    box = js("return studio.figureBox()")
    assert box and box["width"] > 5 and box["height"] > 20, box
    canvas = by_id("canvas")
    shot = Image.open(io.BytesIO(canvas.screenshot_as_png)).convert("RGB")
    pad = 4
    crop = shot.crop((max(0, int(box["x"]) - pad), max(0, int(box["y"]) - pad),
                      min(shot.width, int(box["x"] + box["width"]) + pad),
                      min(shot.height, int(box["y"] + box["height"]) + pad)))
    pixels = np.asarray(crop).reshape(-1, 3).astype(int)
    assert len(np.unique(pixels, axis=0)) > 1, "one colour where the figure stands"
    # the figure is drawn in its stage's colour, which is saturated; floor and grid are grey
    saturated = int(((pixels.max(axis=1) - pixels.min(axis=1)) > 60).sum())
    assert saturated >= 30, f"only {saturated} coloured pixels in the figure's box {box}"
    SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
    d.save_screenshot(str(SCREENSHOT))

    # 6. Downloads: the response as JSON, the request; a saved request loads back.
    by_id("dl-json").click()
    motion = json.loads(_wait_file(downloads / "pmg-motion.json"))
    assert motion["frames"] == FRAMES and len(motion["samples"][0]["joints"]) == FRAMES
    assert motion["seed"] == 11
    by_id("save-request").click()
    saved = json.loads(_wait_file(downloads / "pmg-request.json"))
    assert saved == request
    by_id("text").clear()
    next(li for li in d.find_elements(By.CSS_SELECTOR, "#keyframe-list li")
         if li.text.startswith(f"frame {FRAMES - 1}:")).click()
    by_id("kf-delete").click()
    assert len(js("return studio.buildRequest()").get("keyframes", [])) == 1
    js("document.getElementById('load-file').hidden = false")
    by_id("load-file").send_keys(str(downloads / "pmg-request.json"))
    _wait("the request loaded", lambda: "loaded the request" in by_id("file-message").text)
    reloaded = js("return studio.buildRequest()")
    assert reloaded["text"] == request["text"] and len(reloaded["keyframes"]) == 2
    for a, b in zip(reloaded["keyframes"], request["keyframes"]):
        assert a["frame"] == b["frame"]
        assert max(abs(x - y) for pa, pb in zip(a["joints"], b["joints"]) for x, y in zip(pa, pb)) < 2e-4

    # 7. BVH and GLB: the same request (its seed) asking for the file. A server without
    # that format (not in GET /v1/model's limits.formats) refuses: its error is in the page.
    refused = []
    for fmt, name, magic in [("bvh", "pmg-motion.bvh", b"HIERARCHY"), ("glb", "pmg-motion.glb", b"glTF"),
                             ("glb_bones", "pmg-motion-bones.glb", b"glTF")]:
        by_id(f"dl-{fmt}").click()
        _wait(f"the {fmt} answer", lambda: not by_id("file-message").text.startswith("asking")
              and not by_id(f"dl-{fmt}").get_attribute("disabled"), 60)
        message = by_id("file-message").text
        if fmt in model["limits"]["formats"]:
            assert message.startswith("saved"), message
            assert _wait_file(downloads / name).startswith(magic), name
        else:
            assert re.search(r"\b4(00|22) ", message) and "formats" in message, message
            refused.append(fmt)

    # 8. No console errors since the key was entered (but the refusals of step 7, if any).
    severe = [e for e in _severe(d.get_log("browser"))
              if not (refused and "/v1/generate" in e["message"] and re.search(r"status of 4(00|22)", e["message"]))]
    assert not severe, severe
