"""``viz.live=web``: rerun's web viewer, served by the viz service, renders the run in a browser.

The viz service runs alone in a child process (over the in-memory bus, fed a few messages of the
forest-small scenario, as ``polyhop service viz`` builds it) and prints the viewer's URL. Headless
Chromium, driven over the DevTools protocol on a pipe (no extra Python package), loads that page;
the test waits until the viewer replaced its loading screen with its canvas and checks from
screenshots that it drew the world: not a blank page (pixel variance, not one colour) and the
obstacles' colour on screen. Chromium is Debian's ``chromium`` (``.ci/run`` installs it); without
it the test is skipped. The viz sends 3 s of a run, then nothing: a viewer that follows a live
stream redraws all the time, which on a loaded 2-core box took the test from 22 s to 200 s.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request

import numpy as np
import pytest

from polyhop.deploy.registry import REPO_ROOT

pytestmark = pytest.mark.slow

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
READY_TIMEOUT_S = 300.0  # the viewer's start-up in a software-rendered browser on a loaded CI box
OBSTACLE = np.array([200, 70, 50])  # polyhop.deploy.viz_service.OBSTACLE

# The viz service alone, as `polyhop service viz --set live=web` builds it, fed over the
# in-memory bus; it runs until its stdin closes.
VIZ = r"""
import sys, threading, numpy as np
from polyhop.config import load_config
from polyhop.deploy.memory_bus import MemoryBus, MemoryNetwork
from polyhop.deploy.messages import GraphPath, Obstacles, Reference, State, Status
from polyhop.deploy.registry import REPO_ROOT
from polyhop.deploy.service import ServiceContext
from polyhop.deploy.viz_service import VizService, VizServiceConfig

run_dir, scenario = sys.argv[1], sys.argv[2]
cfg = load_config(VizServiceConfig, REPO_ROOT / "configs/services/viz.yaml",
                  overrides=["live=web", "grpc_port=0", "web_port=0", "timeout_s=600"])
net = MemoryNetwork()
viz = VizService(cfg, ServiceContext(name="viz", bus=MemoryBus(net, "viz").open(),
                                     run_dir=run_dir, scenario=scenario))
viz.configure()
tool = net.bus("tool")
pubs = {}
def put(msg, sub=None):
    import dataclasses
    pub = pubs.setdefault((type(msg), sub), tool.publisher(type(msg), sub))
    pub.put(dataclasses.replace(msg, header=pub.header()))
from polyhop.planning.scenario import load_scenario
sc = load_scenario(scenario)
put(Obstacles.from_polygons([np.asarray(p) for p in sc.obstacles], source="test"))
s = np.array([[0.5, 1.25, 0, 0], [1.5, 1.25, 0.4, 0], [3.0, 1.25, 0, 0]])
T = 2.0
cp = np.stack([s[:-1, :2], s[:-1, :2] + s[:-1, 2:] * T / 3, s[1:, :2] - s[1:, 2:] * T / 3,
               s[1:, :2]], 1)
du = np.full(2, T)
put(GraphPath(plan_id=1, status="ok", nodes=s, control_points_m=cp, durations_s=du,
              goal_m=s[-1]))
put(Reference(status="ok", t0_s=0.0, control_points_m=cp, durations_s=du))
done = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
for i in range(30):  # 3 s of a run, then nothing new: the viewer need not redraw all the time
    x = 0.5 + 0.02 * i
    put(State(t_s=0.1 * i, reduced=[x, 1.25, 0.2, 0], pos_m=[x, 1.25, 0.45],
              joint_pos=[0.02], in_contact=i % 4 < 2))
    put(Status(service="mpc", health="ok", rate_hz=100.0), "mpc")
    viz.step(1.0 + 0.1 * i)
done.wait()
viz.shutdown()
"""


MIN_OBSTACLE_PX = 1000  # the viewer's own orange accents (its welcome page) are ~100


def _obstacle_pixels(shot: np.ndarray) -> int:
    """Pixels of the obstacles' colour below the viewer's top bar."""
    body = shot[48:].astype(int)
    return int((np.abs(body - OBSTACLE).max(axis=2) < 40).sum())


def _browser() -> str | None:
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


class DevTools:
    """Chromium driven over ``--remote-debugging-pipe`` (requests on fd 3, answers on fd 4)."""

    def __init__(self, binary: str, size=(1024, 640)) -> None:
        to_chrome_r, self._w = os.pipe()
        self._r, from_chrome_w = os.pipe()
        self.profile = tempfile.mkdtemp(prefix="polyhop-chromium-")

        def fds() -> None:
            os.dup2(to_chrome_r, 3)
            os.dup2(from_chrome_w, 4)

        self.proc = subprocess.Popen(
            [
                binary,
                "--headless",
                "--no-sandbox",  # root in a container
                "--remote-debugging-pipe",
                "--use-angle=swiftshader",  # WebGL without a GPU
                "--enable-unsafe-swiftshader",
                # the viewer's WebAssembly compiled once (baseline), not again in the background
                "--js-flags=--no-wasm-tier-up",
                "--no-first-run",
                "--mute-audio",
                "--disable-extensions",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                f"--user-data-dir={self.profile}",
                f"--window-size={size[0]},{size[1]}",
                "about:blank",
            ],
            pass_fds=(3, 4),
            preexec_fn=fds,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._n = 0
        self._buf = b""
        self.session = None

    def call(self, method: str, **params):
        self._n += 1
        msg = {"id": self._n, "method": method, "params": params}
        if self.session is not None and not method.startswith("Target."):
            msg["sessionId"] = self.session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        while True:
            while b"\0" not in self._buf:
                chunk = os.read(self._r, 1 << 16)
                if not chunk:
                    raise RuntimeError("chromium closed its DevTools pipe")
                self._buf += chunk
            raw, _, self._buf = self._buf.partition(b"\0")
            answer = json.loads(raw)
            if answer.get("id") == self._n:
                if "error" in answer:
                    raise RuntimeError(f"{method}: {answer['error']}")
                return answer["result"]

    def open(self, url: str) -> None:
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.call("Target.attachToTarget", targetId=target, flatten=True)[
            "sessionId"
        ]
        self.call("Page.enable")
        self.call("Page.navigate", url=url)

    def js(self, expression: str):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True)[
            "result"
        ].get("value")

    def screenshot(self) -> np.ndarray:
        from PIL import Image

        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    def close(self) -> None:
        try:
            self.call("Browser.close")
            self.proc.wait(10)
        except Exception:
            self.proc.kill()
            self.proc.wait()
        for fd in (self._w, self._r):
            os.close(fd)
        shutil.rmtree(self.profile, ignore_errors=True)


VIEWER_READY = """(() => {
  const canvas = document.getElementById('the_canvas_id');
  const loading = document.getElementById('loading_screen');
  const text = document.getElementById('center_text');
  if (text && text.classList.contains('visible')) return 'error: ' + text.innerText;
  return !!canvas && canvas.classList.contains('visible') && canvas.width > 0 &&
         (!loading || !loading.classList.contains('visible')) ? 'ready' : 'loading';
})()"""


def test_web_viewer_renders_the_run(tmp_path) -> None:
    browser = _browser()
    if browser is None:
        pytest.skip(f"no Chromium binary ({', '.join(BROWSERS)}): apt-get install chromium")
    pytest.importorskip("PIL")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    viz = subprocess.Popen(
        [
            sys.executable,
            "-c",
            VIZ,
            str(tmp_path),
            str(REPO_ROOT / "configs/scenarios/forest-small.yaml"),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=REPO_ROOT,
        env=env,
    )
    chrome = None
    lines: list[str] = []
    try:
        url = None
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            line = viz.stdout.readline()
            if not line:
                break
            lines.append(line)
            if line.startswith("viz: web: "):
                url = line.split("viz: web: ", 1)[1].strip()
        assert url, "the viz printed no web viewer URL:\n" + "".join(lines)
        assert (
            url.startswith("http://127.0.0.1:") and "?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A" in url
        )
        with urllib.request.urlopen(url, timeout=30) as page:
            assert page.status == 200 and b"Rerun" in page.read()

        chrome = DevTools(browser)
        chrome.open(url + "&renderer=webgl&theme=dark")
        t0 = time.monotonic()
        state = "loading"
        while time.monotonic() - t0 < READY_TIMEOUT_S:
            state = chrome.js(VIEWER_READY) or "loading"
            if state != "loading":
                break
            time.sleep(1.0)
        assert state == "ready", f"viewer not up after {time.monotonic() - t0:.0f} s: {state}"
        up_s = time.monotonic() - t0
        # the viewer is up (its welcome page first): wait until it draws the world, the
        # obstacles' colour over a good part of the 3-D view (below the top bar)
        shot, seen = chrome.screenshot(), 0
        while time.monotonic() - t0 < READY_TIMEOUT_S:
            shot = chrome.screenshot()
            seen = _obstacle_pixels(shot)
            if seen > MIN_OBSTACLE_PX:
                break
            time.sleep(2.0)
        from PIL import Image

        Image.fromarray(shot).save(tmp_path / "viewer.png")  # to look at after a failure
        took = f"viewer up after {up_s:.0f} s, drawn after {time.monotonic() - t0:.0f} s"
        gray = shot.mean(axis=2)
        assert gray.std() > 10, (
            f"a blank page (std {gray.std():.1f}; {took}): {tmp_path}/viewer.png"
        )
        assert (gray > 245).mean() < 0.9, f"an all-white page ({took}): {tmp_path}/viewer.png"
        assert len(np.unique(shot.reshape(-1, 3), axis=0)) > 50
        assert seen > MIN_OBSTACLE_PX, (
            f"no obstacles drawn ({seen} px; {took}): {tmp_path}/viewer.png"
        )
    finally:
        if chrome is not None:
            chrome.close()
        try:
            viz.stdin.close()
            viz.wait(30)
        except subprocess.TimeoutExpired:
            viz.kill()
            viz.wait()
    assert viz.returncode == 0, "".join(lines) + viz.stdout.read()
    assert (tmp_path / "recording.rrd").stat().st_size > 0
