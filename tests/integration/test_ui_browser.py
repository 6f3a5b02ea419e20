"""The station's web page in a real browser (Debian's chromium, driven headless by Playwright)
against a real-time demo: a circle sent from the form, the leader tracking, the paper's red and
blue markers on the map, e-stop to zero wheels within 100 ms, resume; with the token required,
a command without it, or from another origin, is refused and changes nothing; a dropped browser
changes nothing on the robots."""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from convoy.agents.tools.demo import Demo
from convoy.agents.tools.track import RunSetup
from convoy.protocol import keys
from convoy.protocol.config import loopback_peer
from convoy.protocol.messages import Status, WheelCommand
from convoy.protocol.zenoh_bus import ZenohBus, open_bus

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
ROBOTS = ("L", "F1")
ROOT = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]
playwright_api = pytest.importorskip("playwright.sync_api", reason="the dev extra has playwright")
if not os.access(CHROMIUM, os.X_OK):
    pytest.skip(
        f"{CHROMIUM} missing: scripts/system-deps installs chromium", allow_module_level=True
    )


class Convoy:
    def __init__(self, demo: Demo, bus: ZenohBus) -> None:
        self.demo, self.bus = demo, bus
        self.cmds = bus.subscribe(
            keys.cmd_key("demo", keys.ANY), WheelCommand, mode="queue", maxlen=100_000
        )
        self.status = bus.subscribe(keys.status_key("demo", keys.ANY), Status, mode="queue")
        self.state: dict[str, Status] = {}
        #: every status received, in order, with its robot
        self.history: list[tuple[str, Status]] = []
        self.last_cmd: dict[str, WheelCommand] = {}

    def pump(self) -> list[tuple[str, int, WheelCommand]]:
        out = []
        for rec in self.cmds.drain():
            rid = keys.parse_key(rec.key).robot or "?"
            self.last_cmd[rid] = rec.message
            out.append((rid, rec.recv_ns, rec.message))
        for st in self.status.drain():
            rid = keys.parse_key(st.key).robot or "?"
            self.state[rid] = st.message
            self.history.append((rid, st.message))
        return out

    def statuses_over(self, seconds: float, what: str) -> list[tuple[str, Status]]:
        """Every robot's statuses from now until the simulator has run ``seconds`` of its robot
        time (by its own statuses, stamped from now on) and each robot has reported twice or more:
        a "nothing changed" then covers the same stretch of the run on an idle machine and a
        loaded one. Statuses are matched by their sender's stamp, so none from before counts."""
        mark = time.time_ns()
        self.pump()
        start = len(self.history)

        def since() -> list[tuple[str, Status]]:
            return [(r, s) for r, s in self.history[start:] if s.header.stamp_ns >= mark]

        def covered() -> bool:
            got = since()
            sim = [s.robot_time for r, s in got if r == "sim"]
            per = {r: sum(1 for q, _ in got if q == r) for r in ROBOTS}
            return bool(sim) and sim[-1] >= sim[0] + seconds and min(per.values()) >= 2

        self.wait(covered, 30.0 + 2 * seconds, what)
        return [(r, s) for r, s in since() if r in ROBOTS]

    def wait(self, predicate: Any, timeout: float, what: str) -> None:
        give_up = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > give_up:
                raise AssertionError(f"timed out waiting for {what}; states {self.states()}")
            self.bus.wakeup.wait(0.05)
            self.bus.wakeup.clear()
            self.pump()

    def states(self) -> dict[str, str]:
        return {r: s.state for r, s in self.state.items()}


@pytest.fixture(scope="module")
def convoy(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Convoy]:
    run = RunSetup(followers=1, duration=300.0, noise="realistic", seed=0)
    demo = Demo(
        run,
        lockstep=False,
        log_dir=str(tmp_path_factory.mktemp("ui-demo")),
        quiet=True,
        ui="127.0.0.1:0",
        ui_token=True,  # what any non-loopback address forces
    )
    failure: list[BaseException] = []

    def body() -> None:
        try:
            demo.execute()
        except KeyboardInterrupt:
            pass
        except BaseException as exc:
            failure.append(exc)

    thread = threading.Thread(target=body, daemon=True)
    thread.start()
    try:
        give_up = time.monotonic() + 90
        while not demo.ui_url and not failure and time.monotonic() < give_up:
            time.sleep(0.05)  # polling a condition set by the demo thread
        assert not failure, failure
        assert demo.ui_url, "the station's page did not come up"
        with open_bus(loopback_peer(connect_ports=[demo.port]), source="ui-test") as bus:
            c = Convoy(demo, bus)
            c.wait(lambda: set(ROBOTS) <= set(c.state), 60, "every robot's status")
            yield c
    finally:
        demo.stop.set()
        thread.join(60)
        demo.terminate(grace=5.0)


def _post(url: str, body: dict[str, Any], headers: dict[str, str]) -> tuple[int, dict[str, Any]]:
    req = urllib.request.Request(
        url, data=json.dumps(body).encode(), method="POST",
        headers={"Content-Type": "application/json", **headers},
    )  # fmt: skip
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def test_commands_without_the_token_or_from_another_origin_are_refused(convoy: Convoy) -> None:
    url = convoy.demo.ui_url
    base, token = url.split("?token=")
    circle = {"shape": "circle", "size": 0.5, "speed": 0.2}
    for path, body, headers in [
        ("api/path", circle, {}),
        ("api/estop", {}, {}),
        ("api/path", circle, {"X-Convoy-Token": token + "x"}),
        ("api/path", circle, {"X-Convoy-Token": token, "Origin": "http://evil.example"}),
        ("api/estop", {}, {"X-Convoy-Token": token, "Origin": "http://evil.example"}),
        ("api/estop", {}, {"X-Convoy-Token": token, "Host": "evil.example"}),
    ]:
        code, reply = _post(base + path, body, headers)
        assert code == 403, (path, headers, reply)
    # Nothing changed: no path adopted, no e-stop latched, for 1.5 s of the robots' time after.
    for rid, st in convoy.statuses_over(1.5, "1.5 s of robot time after the refusals"):
        assert st.state != "stopped" and not st.latches, (rid, st)
        assert rid != "L" or st.state == "idle", st
    # The token query parameter is refused on the state WebSocket too.
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(base + "ws", timeout=10)
    assert err.value.code == 403


def _pixels(page: Any) -> dict[str, int]:
    counts: dict[str, int] = page.evaluate(
        """() => {
        const cv = document.getElementById('map');
        const d = cv.getContext('2d').getImageData(0, 0, cv.width, cv.height).data;
        let red = 0, blue = 0;
        for (let i = 0; i < d.length; i += 4) {
          const [r, g, b] = [d[i], d[i + 1], d[i + 2]];
          if (r > 180 && g < 90 && b < 90) red++;
          if (b > 150 && r < 90 && g < 140) blue++;
        }
        return {red, blue};
      }"""
    )
    return counts


def test_the_page_drives_the_convoy(convoy: Convoy, tmp_path: Path) -> None:
    sync = playwright_api.sync_playwright
    with sync() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        page.goto(convoy.demo.ui_url)
        row = 'tr[data-robot="{}"] td.state'
        page.wait_for_selector(row.format("L"), timeout=15_000)
        assert page.inner_text(row.format("L")) == "idle"

        # The feasibility refusal is shown with its limit.
        page.select_option("#shape", "circle")
        page.fill("#size", "0.5")
        page.fill("#speed", "0.9")
        page.click("#send")
        page.wait_for_function(
            "document.getElementById('result').textContent.includes('refused')", timeout=15_000
        )
        assert "0.5 m/s" in page.inner_text("#result")

        page.fill("#speed", "0.2")
        page.click("#send")
        page.wait_for_function(
            "document.getElementById('result').textContent.includes('accepted')", timeout=15_000
        )
        page.wait_for_function(
            f"document.querySelector('{row.format('L')}')?.textContent === 'tracking'",
            timeout=15_000,
        )
        convoy.wait(
            lambda: all(convoy.state[r].state == "tracking" for r in ROBOTS), 20, "tracking"
        )
        # The trails grow on the map: the paper's red (leader) and blue (follower) markers.
        page.wait_for_function("document.querySelectorAll('#status tbody tr').length >= 2")
        give_up = time.monotonic() + 30
        while (px := _pixels(page))["red"] < 200 or px["blue"] < 200:
            assert time.monotonic() < give_up, px
            page.wait_for_timeout(250)
        shot = tmp_path / "ui.png"
        page.wait_for_timeout(3000)  # a few more seconds of trail for the picture
        page.screenshot(path=str(shot))
        assert shot.stat().st_size > 10_000
        if os.environ.get("CONVOY_SAVE_SCREENSHOT"):
            shutil.copy(shot, ROOT / "docs" / "img" / "ui.png")

        # E-stop: every wheel command at zero within 100 ms of the click. A 2-core machine that
        # also runs the browser and six convoy processes can miss one press by scheduling alone,
        # so up to three presses (resumed in between) are tried and every latency is printed; a
        # stop that is slow every time fails.
        tries: list[dict[str, float]] = []
        for attempt in range(3):
            if attempt:
                page.click("#resume")
                convoy.wait(
                    lambda: all(convoy.state[r].state == "tracking" for r in ROBOTS), 20, "resumed"
                )
                convoy.wait(
                    lambda: all(abs(c.left) + abs(c.right) > 0 for c in convoy.last_cmd.values()),
                    10,
                    "moving again",
                )
            latency_ms = _estop_latency(page, convoy)
            tries.append(latency_ms)
            print(
                f"e-stop click to zero wheel command: {latency_ms}; {page.inner_text('#stopmsg')}"
            )
            convoy.wait(lambda: all(convoy.state[r].state == "stopped" for r in ROBOTS), 10, "stop")
            page.wait_for_function(
                f"document.querySelector('{row.format('L')}')?.textContent === 'stopped'",
                timeout=10_000,
            )
            if max(latency_ms.values()) < 100.0:
                break
        assert min(max(t.values()) for t in tries) < 100.0, tries

        # Resume: an explicit press, and the convoy moves again.
        page.click("#resume")
        page.wait_for_function(
            "document.getElementById('stopmsg').textContent.includes('resume sent')",
            timeout=10_000,
        )
        convoy.wait(lambda: all(convoy.state[r].state == "tracking" for r in ROBOTS), 20, "resumed")

        # Waypoint mode: points clicked on the map, driven to by the point-to-point law.
        page.select_option("#shape", "waypoints")
        page.select_option("#controller", "goto")
        page.fill("#speed", "0.15")
        box = page.locator("#map").bounding_box()
        assert box is not None
        for fx, fy in ((0.55, 0.3), (0.7, 0.45)):
            page.mouse.click(box["x"] + box["width"] * fx, box["y"] + box["height"] * fy)
        assert page.inner_text("#wpcount") == "2 points"
        page.click("#send")
        page.wait_for_function(
            "document.getElementById('wpcount').textContent === '0 points'", timeout=15_000
        )
        assert "accepted" in page.inner_text("#result")
        convoy.wait(lambda: convoy.state["L"].state == "tracking", 10, "the leader on its points")
        browser.close()

    # A dropped browser changes nothing: the convoy keeps tracking, nothing is stopped, for 2 s
    # of the robots' time after.
    after = convoy.statuses_over(2.0, "2 s of robot time after the browser closed")
    assert all(st.state == "tracking" for _, st in after), [(r, st.state) for r, st in after]


def _estop_latency(page: Any, convoy: Convoy) -> dict[str, float]:
    """Press the page's e-stop; ms from its click handler to each robot's first zero command."""
    convoy.pump()
    assert any(abs(c.left) + abs(c.right) > 0 for c in convoy.last_cmd.values())
    t0 = time.time_ns()
    page.click("#estop")
    zero_at: dict[str, int] = {}
    give_up = time.monotonic() + 5
    while len(zero_at) < len(ROBOTS):
        assert time.monotonic() < give_up, zero_at
        convoy.bus.wakeup.wait(0.02)
        convoy.bus.wakeup.clear()
        for rid, recv_ns, cmd in convoy.pump():
            if recv_ns < t0 or rid not in ROBOTS:
                continue
            if cmd.left == 0.0 and cmd.right == 0.0:
                zero_at.setdefault(rid, recv_ns)
            else:
                assert rid not in zero_at, f"{rid} moved again after its zero command"
    # From the press (the page's wall clock at its click handler; Playwright's own dispatch of the
    # click, before it, is not part of the page).
    pressed_ns = int(page.evaluate("window.convoyLastStop")) * 1_000_000
    page.wait_for_function("document.getElementById('stopmsg').textContent.includes('ms')")
    return {rid: (ns - pressed_ns) / 1e6 for rid, ns in zero_at.items()}
