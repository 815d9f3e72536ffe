"""The live dashboard (:mod:`hil.service.dashboard`): its routes, its WebSocket stream and the page itself.

The stream and page tests run against a REAL :class:`~hil.core.session.Session` on the simulated beam,
ticking in real time (50 ms) in its own thread, as the daemon runs it. The browser test drives the
page in headless Chromium and, once :mod:`hil.service.api` exists, presses E-STOP through the real API.
"""

from __future__ import annotations

import asyncio
import importlib.util
import json
import threading
import time
import urllib.parse
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from aiohttp import WSCloseCode, WSMsgType, web

from hil.config import load_config
from hil.core.clock import MonotonicClock
from hil.core.control import LiveFeed
from hil.core.rig import build_rig
from hil.core.session import RunOptions, Session
from hil.service.dashboard import STATIC_FILES, UPDATE_INTERVAL_S, UpdateCursor, add_routes, hello_message

ROOT = Path(__file__).resolve().parents[3]
BEAM_SIM = ROOT / "deploy" / "beam-sim.toml"
SCREENSHOT = ROOT / "var" / "screenshots" / "dashboard.png"
CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
CHARTS = {
    "plot-a": ["ball position"],
    "plot-b": ["beam angle"],
    "plot-command": ["command"],
    "plot-reward": ["reward"],
    "plot-episodes": ["ticks per episode", "mean of 10"],
}
"""The page's uPlot charts (element id) and the series each one's legend names."""
TOKEN = "dashboard-test-token"
HAVE_API = importlib.util.find_spec("hil.service.api") is not None
TICK_KEYS = {"seq", "t", "tick", "obs", "filtered", "command", "reward", "mode"}
UPDATE_KEYS = {
    "type",
    "ticks",
    "mode",
    "learning",
    "failures",
    "longest_run_ticks",
    "ticks_total",
    "run_ticks",
    "session_ticks",
    "episodes",
    "episodes_total",
    "sensor_names",
    "rig",
    "kind",
}


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll ``predicate`` until true; fail after ``timeout_s`` saying what did not happen."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


def strict_json(text: str) -> Any:
    """json.loads that refuses NaN/Infinity, as a browser's JSON.parse does."""

    def refuse(name: str) -> None:
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture
def beam_session() -> Iterator[Session]:
    """A real session on the simulated beam, ticking in real time in its own thread."""
    cfg = load_config(BEAM_SIM)
    clock = MonotonicClock()
    rig = build_rig(cfg, clock=clock, seed=0)
    feed = LiveFeed(sensor_names=tuple(c.name for c in rig.backend.spec.sensors))
    options = RunOptions(seed=0, duration_s=30, checkpoints=False, resume=False)
    session = Session(rig, clock, options, feed=feed)
    errors: list[BaseException] = []

    def run() -> None:
        try:
            session.run()
        except BaseException as exc:  # reported by the fixture: a thread's exception is lost
            errors.append(exc)

    thread = threading.Thread(target=run, name="beam-session", daemon=True)
    thread.start()
    try:
        wait_for(lambda: feed.seq > 0 or bool(errors), 10.0, "the session's first tick")
        assert not errors, errors
        yield session
    finally:
        session.stop()
        thread.join(5.0)
    assert not thread.is_alive(), "the session did not stop"
    assert not errors, errors


def dashboard_app(session: Session) -> web.Application:
    app = web.Application()
    add_routes(app, session)
    return app


# -- messages, without a server ------------------------------------------------------------------
def fake_session(feed: LiveFeed, failures: int = 0) -> Any:
    """Just the attributes the dashboard reads (the message logic, without a loop)."""
    sensors = (SimpleNamespace(name="a", unit="m"), SimpleNamespace(name="b", unit="rad"))
    return SimpleNamespace(
        mode="active",
        learning=True,
        session_ticks=0,
        progress=SimpleNamespace(ticks=0, failures=failures, longest_run_ticks=0, run_ticks=0),
        feed=feed,
        loop=SimpleNamespace(period_s=0.05),
        rig=SimpleNamespace(
            config=SimpleNamespace(rig=SimpleNamespace(id="fake", kind="beam")),
            backend=SimpleNamespace(spec=SimpleNamespace(sensors=sensors)),
        ),
    )


def test_update_sends_new_ticks_once_and_non_finite_values_as_null() -> None:
    feed = LiveFeed(capacity=8, sensor_names=("a", "b"))
    session = fake_session(feed)
    cursor = UpdateCursor()
    assert cursor.update(session)["ticks"] == []
    feed.append(0.0, 0, [0.1, float("nan")], [0.0], 1.5, float("nan"), "active")
    feed.append(0.05, 1, [0.2, 0.3], [float("inf")], -1.0, 0.0, "fault")
    msg = strict_json(json.dumps(cursor.update(session), allow_nan=False))
    assert set(msg) == UPDATE_KEYS
    assert [t["tick"] for t in msg["ticks"]] == [0, 1]
    assert set(msg["ticks"][0]) == TICK_KEYS
    assert msg["ticks"][0]["obs"] == [0.1, None]
    assert msg["ticks"][0]["reward"] is None
    assert msg["ticks"][1]["filtered"] == [None]
    assert msg["ticks"][1]["mode"] == "fault"
    assert cursor.update(session)["ticks"] == []  # nothing new: nothing resent
    feed.append(0.1, 2, [0.0, 0.0], [0.0], 0.0, 0.0, "active")
    assert [t["seq"] for t in cursor.update(session)["ticks"]] == [3]


def test_episodes_whole_deque_first_then_only_new_ones_even_when_the_deque_is_full() -> None:
    feed = LiveFeed(capacity=4)
    session = fake_session(feed)

    def fail(*ticks: int) -> None:
        for n in ticks:  # the loop's order: count the failure, then append the episode
            session.progress.failures += 1
            feed.episode(n)

    fail(10, 20)
    cursor = UpdateCursor()
    assert cursor.update(session)["episodes"] == [10, 20]
    assert cursor.update(session)["episodes"] == []
    fail(30)
    assert cursor.update(session)["episodes"] == [30]
    fail(40, 50, 60)  # the deque fills up and drops 10 and 20
    msg = cursor.update(session)
    assert msg["episodes"] == [40, 50, 60]
    assert msg["episodes_total"] == 6
    fail(70)
    assert cursor.update(session)["episodes"] == [70]
    late = UpdateCursor()  # a client connecting now gets what the deque still holds
    assert late.update(session)["episodes"] == [40, 50, 60, 70]


def test_hello_names_the_rig_and_its_sensors() -> None:
    session = fake_session(LiveFeed(sensor_names=("a", "b")))
    assert hello_message(session) == {
        "type": "hello",
        "rig": "fake",
        "kind": "beam",
        "sensor_names": ["a", "b"],
        "sensor_units": ["m", "rad"],
        "period_s": 0.05,
    }


# -- routes and the stream, through aiohttp's test client, on a real session -------------------
@pytest.mark.asyncio
async def test_page_and_static_files(aiohttp_client: Any, beam_session: Session) -> None:
    client = await aiohttp_client(dashboard_app(beam_session))
    resp = await client.get("/")
    assert resp.status == 200
    assert resp.content_type == "text/html"
    assert resp.charset == "utf-8"
    assert "script-src 'self'" in resp.headers["Content-Security-Policy"]
    page = await resp.text()
    assert '<script src="/static/dashboard.js"' in page
    assert '<script src="/static/vendor/uPlot.iife.min.js"' in page  # the vendored charts, served here
    assert "http://" not in page and "https://" not in page  # nothing from outside (no CDN)
    for element_id in ("mode", "ticks", "failures", "longest", "command", "token", "estop", "clear", "reply"):
        assert f'id="{element_id}"' in page, element_id
    assert 'id="token" type="password"' in page

    for name, content_type in STATIC_FILES.items():
        resp = await client.get(f"/static/{name}")
        assert resp.status == 200, name
        assert resp.content_type == content_type, name
        assert resp.headers["X-Content-Type-Options"] == "nosniff"
        body = await resp.read()
        assert body == (ROOT / "hil" / "service" / "dashboard" / "static" / name).read_bytes()
    js = await (await client.get("/static/dashboard.js")).text()
    assert "sessionStorage" in js and "Bearer " in js and "new WebSocket(" in js

    # Only the files listed: no listing, no other file of the package, no traversal.
    for bad in ("", "__init__.py", "..%2F__init__.py", "../__init__.py", "static", "x.js", "vendor",
                "vendor%2FuPlot.min.css", "vendor/LICENSE", "vendor/README.md", "vendor/dashboard.js",
                "vendor/..%2Fdashboard.js"):  # fmt: skip
        resp = await client.get(f"/static/{bad}")
        assert resp.status == 404, bad
    vendor = ROOT / "hil" / "service" / "dashboard" / "static" / "vendor"
    assert "MIT License" in (vendor / "LICENSE").read_text()
    assert "1.6.32" in (vendor / "README.md").read_text()
    assert (
        (vendor / "uPlot.iife.min.js")
        .read_text()
        .startswith("/*! https://github.com/leeoniya/uPlot (v1.6.32) */")
    )


@pytest.mark.asyncio
async def test_websocket_hello_then_updates_whose_ticks_advance(
    aiohttp_client: Any, beam_session: Session
) -> None:
    client = await aiohttp_client(dashboard_app(beam_session))
    async with client.ws_connect("/ws") as ws:
        hello = strict_json(await ws.receive_str(timeout=2.0))
        assert hello["type"] == "hello"
        assert hello["rig"] == "beam-sim"
        assert hello["kind"] == "beam"
        assert hello["sensor_names"][:2] == ["ball_position_m", "beam_angle_rad"]

        updates: list[dict[str, Any]] = []
        t0 = time.monotonic()
        # Until three updates with new ticks arrived (~2 ticks per 100 ms update at 20 Hz).
        while sum(1 for u in updates if u["ticks"]) < 3:
            assert time.monotonic() - t0 < 5.0, f"ticks did not advance: {updates}"
            updates.append(strict_json(await ws.receive_str(timeout=2.0)))

        for update in updates:
            assert update["type"] == "update"
            assert set(update) == UPDATE_KEYS
            assert update["rig"] == "beam-sim" and update["kind"] == "beam"
            assert update["mode"] in ("inactive", "active", "fault", "estop")
            for tick in update["ticks"]:
                assert set(tick) == TICK_KEYS
                assert len(tick["obs"]) == len(hello["sensor_names"])
        seqs = [t["seq"] for u in updates for t in u["ticks"]]
        ticks = [t["tick"] for u in updates for t in u["ticks"]]
        times = [t["t"] for u in updates for t in u["ticks"]]
        assert seqs == sorted(set(seqs)), "a tick sent twice or out of order"
        assert ticks == sorted(ticks) and times == sorted(times)
        assert seqs[-1] == seqs[0] + len(seqs) - 1, "ticks skipped while the client kept up"
        assert updates[-1]["ticks_total"] > updates[0]["ticks_total"]
        # The first update carries the history; later ones only what is new.
        assert len(updates[0]["ticks"]) >= 1
        assert all(len(u["ticks"]) < 20 for u in updates[1:])
        span_s = time.monotonic() - t0
        assert span_s < len(updates) * UPDATE_INTERVAL_S * 3, "updates much slower than every 100 ms"


@pytest.mark.asyncio
async def test_shutdown_closes_open_websockets_promptly(aiohttp_client: Any, beam_session: Session) -> None:
    client = await aiohttp_client(dashboard_app(beam_session))
    ws = await client.ws_connect("/ws")
    assert strict_json(await ws.receive_str(timeout=2.0))["type"] == "hello"
    t0 = time.monotonic()
    closing = asyncio.create_task(client.server.close())  # runs the app's on_shutdown
    msg = await ws.receive(timeout=3.0)
    while msg.type == WSMsgType.TEXT:  # updates already in flight
        msg = await ws.receive(timeout=3.0)
    await asyncio.wait_for(closing, 3.0)
    assert msg.type == WSMsgType.CLOSE
    assert ws.close_code == WSCloseCode.GOING_AWAY
    assert time.monotonic() - t0 < 1.5
    await ws.close()


@pytest.mark.skipif(not HAVE_API, reason="hil/service/api.py (build_app) not written yet")
def test_api_app_serves_the_dashboard(beam_session: Session) -> None:
    from hil.service.api import build_app

    routes = {res.canonical for res in build_app(beam_session, token=TOKEN).router.resources()}
    assert {"/", "/static/{name}", "/ws"} <= routes


# -- the page in a real browser ------------------------------------------------------------------
class ThreadedServer:
    """An aiohttp app on 127.0.0.1 (a free port) served from its own thread and event loop."""

    def __init__(self, app: web.Application, port: int = 0) -> None:
        self.app = app
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="dashboard-test-http", daemon=True)
        self.runner: web.AppRunner | None = None
        self.port = port

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

    def start(self) -> None:
        self.thread.start()

        async def up() -> tuple[web.AppRunner, int]:
            runner = web.AppRunner(self.app, shutdown_timeout=2.0)
            await runner.setup()
            await web.TCPSite(runner, "127.0.0.1", self.port).start()
            return runner, runner.addresses[0][1]

        self.runner, self.port = asyncio.run_coroutine_threadsafe(up(), self.loop).result(10.0)

    def stop(self) -> None:
        if self.thread.is_alive():
            if self.runner is not None:
                asyncio.run_coroutine_threadsafe(self.runner.cleanup(), self.loop).result(10.0)
            asyncio.run_coroutine_threadsafe(self.loop.shutdown_default_executor(), self.loop).result(5.0)
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(5.0)
        self.loop.close()


def requested_urls(performance_log: list[dict[str, Any]]) -> list[str]:
    """The URLs of the requests in Chrome's performance log (its ``Network.requestWillBeSent``
    events, the WebSocket's ``Network.webSocketCreated``)."""
    urls = []
    for entry in performance_log:
        message = json.loads(entry["message"])["message"]
        if message["method"] == "Network.requestWillBeSent":
            urls.append(message["params"]["request"]["url"])
        elif message["method"] == "Network.webSocketCreated":
            urls.append(message["params"]["url"])
    return urls


def browser_app(session: Session) -> web.Application:
    """The daemon's app (API and dashboard) when hil.service.api exists, else the dashboard alone."""
    if not HAVE_API:
        return dashboard_app(session)
    from hil.service.api import build_app

    app = build_app(session, token=TOKEN)
    if "/ws" not in {res.canonical for res in app.router.resources()}:
        add_routes(app, session)  # an api.py that does not wire the dashboard in yet
    return app


@pytest.mark.skipif(
    not (CHROMIUM.exists() and CHROMEDRIVER.exists()),
    reason=f"the browser test needs {CHROMIUM} and {CHROMEDRIVER} (apt install chromium chromium-driver)",
)
def test_page_in_headless_chromium(beam_session: Session) -> None:
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1400,1000"):
        options.add_argument(arg)
    # The performance log carries every network request the page makes (Chrome's DevTools events).
    options.set_capability("goog:loggingPrefs", {"browser": "ALL", "performance": "ALL"})
    service = webdriver.ChromeService(str(CHROMEDRIVER))

    server = ThreadedServer(browser_app(beam_session))
    driver = None
    try:
        server.start()
        driver = webdriver.Chrome(options=options, service=service)
        driver.get(server.url)
        wait = WebDriverWait(driver, 10.0, poll_frequency=0.05)

        def text(element_id: str) -> str:
            return driver.find_element(By.ID, element_id).text.strip()

        wait.until(lambda d: text("ticks").isdigit(), "no tick count on the page")
        values = [text("ticks")]
        for _ in range(2):  # the count changes twice: the page is live, not a one-off render
            wait.until(lambda d: text("ticks") != values[-1], "#ticks stopped changing")
            values.append(text("ticks"))
        assert int(values[0]) < int(values[1]) < int(values[2]), values
        assert text("rig") == "beam-sim"
        assert text("mode").lower() in ("active", "fault")  # CSS upper-cases it on screen
        assert text("command").endswith(" V")
        assert text("failures").isdigit() and text("longest").isdigit()
        assert driver.find_element(By.ID, "token").get_attribute("type") == "password"

        # The uPlot charts: one drawn canvas each, and a legend naming the chart's series.
        for chart_id, labels in CHARTS.items():
            chart = driver.find_element(By.ID, chart_id)
            canvases = chart.find_elements(By.CSS_SELECTOR, ".uplot canvas")
            assert len(canvases) == 1, chart_id
            width, height = (int(canvases[0].get_attribute(a) or 0) for a in ("width", "height"))
            assert width > 100 and height > 100, (chart_id, width, height)
            legend = chart.find_element(By.CSS_SELECTOR, ".u-legend").text
            assert all(label in legend for label in labels), (chart_id, legend)
        # Once ticks arrived, the legend shows the newest values (not "–"): the charts have data.
        wait.until(
            lambda d: d.find_element(
                By.CSS_SELECTOR, "#plot-command .u-series:nth-child(2) .u-value"
            ).text.endswith(" V"),
            "the command chart's legend shows no value",
        )
        # Dragging across a time chart zooms the time charts; a double-click follows live again.
        over = driver.find_element(By.CSS_SELECTOR, "#plot-a .u-over")
        ActionChains(driver).move_to_element_with_offset(over, -over.size["width"] // 4, 0).click_and_hold()\
            .move_by_offset(over.size["width"] // 3, 0).release().perform()  # fmt: skip
        wait.until(lambda d: text("view").startswith("zoomed"), f"no zoom after a drag: {text('view')!r}")
        ActionChains(driver).double_click(over).perform()
        wait.until(lambda d: text("view").startswith("live"), "a double-click did not follow live again")

        SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
        assert driver.save_screenshot(str(SCREENSHOT)), "screenshot not written"

        if HAVE_API:
            driver.find_element(By.ID, "token").send_keys(TOKEN)
            driver.find_element(By.ID, "estop").click()
            wait.until(
                lambda d: beam_session.mode == "estop" and text("mode").lower() == "estop",
                f"E-STOP did not reach the loop and the page (reply: {text('reply')!r})",
            )
            wait.until(lambda d: "200" in text("reply"), "no 200 reply shown for E-STOP")
            # The token survives a reload (sessionStorage), and CLEAR brings control back.
            driver.refresh()
            wait.until(lambda d: text("mode").lower() == "estop", "page did not reconnect after reload")
            assert driver.find_element(By.ID, "token").get_attribute("value") == TOKEN
            driver.find_element(By.ID, "clear").click()
            wait.until(
                lambda d: beam_session.mode != "estop" and text("mode").lower() != "estop",
                f"CLEAR did not release the e-stop (reply: {text('reply')!r})",
            )

        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert not errors, errors  # a script error or a CSP violation shows up here
        # Every request the page made went to this server (no CDN, no font or map service).
        urls = requested_urls(driver.get_log("performance"))
        assert any(u.endswith("/static/vendor/uPlot.iife.min.js") for u in urls), urls
        here = f"127.0.0.1:{server.port}"
        off_host = [u for u in urls if urllib.parse.urlsplit(u).netloc != here and not u.startswith("data:")]
        assert not off_host, off_host

        # The daemon's web server restarts: the page notices and reconnects by itself.
        port = server.port
        server.stop()
        wait.until(lambda d: text("conn").startswith("disconnected"), "page did not notice the drop")
        server = ThreadedServer(browser_app(beam_session), port=port)
        server.start()
        before = text("ticks")
        wait.until(lambda d: text("conn") == "live" and text("ticks") != before, "page did not reconnect")
    finally:
        if driver is not None:
            driver.quit()
        server.stop()


@pytest.mark.asyncio
async def test_websocket_refuses_foreign_origins_and_rebound_hosts(
    aiohttp_client: Any, beam_session: Session
) -> None:
    client = await aiohttp_client(dashboard_app(beam_session))
    port = client.port
    for headers in (
        {"Origin": "http://evil.example"},  # cross-site WebSocket hijacking
        {"Host": f"rebind.evil.example:{port}"},  # DNS rebinding: the page's name, our address
        {"Host": f"rebind.evil.example:{port}", "Origin": f"http://rebind.evil.example:{port}"},
        {"Origin": f"http://127.0.0.1:{port + 1}"},  # another port is another origin
    ):
        resp = await client.get("/ws", headers={"Connection": "Upgrade", "Upgrade": "websocket",
                                                "Sec-WebSocket-Version": "13",
                                                "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
                                                **headers})  # fmt: skip
        assert resp.status == 403, headers
    # The dashboard's own page (same origin) and non-browser clients (no Origin) are served.
    async with client.ws_connect("/ws", headers={"Origin": f"http://127.0.0.1:{port}"}) as ws:
        assert strict_json(await ws.receive_str(timeout=2.0))["type"] == "hello"


def test_ws_refusal_rules() -> None:
    from hil.service.dashboard import ws_refusal

    assert ws_refusal("127.0.0.1:8080", None, set()) is None
    assert ws_refusal("[::1]:8080", "http://[::1]:8080", set()) is None
    assert ws_refusal("localhost:8080", "http://localhost:8080", set()) is None
    assert ws_refusal("rig.lab:8080", None, {"rig.lab"}) is None
    assert ws_refusal("rig.lab:8080", None, set()) is not None
    assert ws_refusal(None, None, set()) is not None
    assert ws_refusal("127.0.0.1:8080", "null", set()) is not None
