"""The operator console in a real headless browser: real brokers, real MQTT, the real page.

A person's answers travel page -> WebSocket -> console server -> MQTT -> the drone's
OperatorChannel, so each test drives Debian's chromium with Playwright (mouse drags on the
canvas, button clicks) and checks what arrives on the drone side: a SITL flight that trains on
the box drawn, "not visible", a malformed answer refused with its reason shown, and a recorded
scene annotated through the page. Set CURIOSITY_CONSOLE_SCREENSHOT=docs/console.png to keep the
screenshot the flight test takes.
"""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import json
import logging
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Coroutine, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from curiosity_cli import build_parser
from flight.broker import free_port
from flight.cli import fly_sitl
from flight.console import ConsoleConfig, console_thread
from flight.operator import OperatorChannel, OperatorConfig
from orbit.coco import read_document, read_space, set_annotation, write_space
from orbit.space import ExplorationSpace
from tests.support.browser_operator import CHROMIUM, open_console
from tests.support.data import read_jsonl
from trainee.detector import Detections

pytest.importorskip("playwright.sync_api")
pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="chromium not installed (scripts/install.sh --test)"
)


class Background:
    """An event loop in a thread: the drone side runs there while Playwright drives the page."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()

    def submit(self, coro: Coroutine[Any, Any, Any]) -> Future[Any]:
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5.0)


@pytest.fixture(scope="module", params=["mosquitto", "embedded"])
def drone(request: pytest.FixtureRequest) -> Iterator[tuple[OperatorConfig, Any, Background]]:
    """The console on each kind of broker (they order a reply's echo and its PUBACK
    differently), and the drone's channel open on a background loop."""
    bg = Background()
    broker = request.getfixturevalue(request.param)
    op = OperatorConfig(host=broker.host, port=broker.port, mission_id="console", timeout_s=20)
    channel = OperatorChannel(op)
    bg.submit(channel.__aenter__()).result(10)
    with console_thread(ConsoleConfig(operator=op, port=0)) as console:
        yield channel, console, bg
    bg.submit(channel.__aexit__(None, None, None)).result(10)
    bg.close()


def view(w: int = 160, h: int = 120) -> np.ndarray:
    image = np.full((h, w, 3), 40, np.uint8)
    image[h // 4 : h // 2, w // 3 : w // 2] = (220, 60, 40)
    return image


def wait_pending(page: Any, n: int, timeout_s: float = 20.0) -> None:
    page.wait_for_function(
        f"document.body.dataset.pending === '{n}' && (!current || image !== null)",
        timeout=timeout_s * 1000,
    )


def settled_box(page: Any, selector: str, tries: int = 50) -> dict[str, float]:
    """The element's bounding box once it stays put over two animation frames: a layout still
    settling (a large frame just drawn beside it) would move it under the mouse (seen on CI)."""
    before = page.locator(selector).bounding_box()
    for _ in range(tries):
        page.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
        after = page.locator(selector).bounding_box()
        if after == before:
            return after
        before = after
    raise AssertionError(f"{selector} kept moving: {before}")


def drag(page: Any, start: tuple[float, float], end: tuple[float, float]) -> list[float]:
    """Drag on the request canvas between fractions of its shown size; the box in image px.
    A drag during which the canvas moved is dragged again (the console maps each pointer
    event through the canvas's place at that event, so the box would not be the one meant)."""
    width, height = page.evaluate("[current.request.width, current.request.height]")
    for _ in range(3):
        bb = settled_box(page, "#request-canvas")
        page.mouse.move(bb["x"] + start[0] * bb["width"], bb["y"] + start[1] * bb["height"])
        page.mouse.down()
        page.mouse.move(bb["x"] + end[0] * bb["width"], bb["y"] + end[1] * bb["height"], steps=6)
        page.mouse.up()
        if page.locator("#request-canvas").bounding_box() == bb:
            break
    return [start[0] * width, start[1] * height, end[0] * width, end[1] * height]


@pytest.mark.slow
def test_flight_trains_on_the_box_drawn_in_the_console(tmp_path: Path, page: Any) -> None:
    out, port = tmp_path / "flight", free_port()
    flags = ["--steps", "2", "--policy", "jump7", "--seed", "1", "--clock-rate", "8"]
    args = build_parser().parse_args(
        ["fly", "--sitl", "--out", str(out), *flags, "--console", str(port)]
    )
    with ThreadPoolExecutor(1) as pool:
        flight = pool.submit(fly_sitl, args, "embedded")
        open_console(page, f"http://127.0.0.1:{port}/", timeout_s=90.0)
        page.fill("#operator-name", "alice")
        wait_pending(page, 1, timeout_s=60.0)  # jump7 asks at step 0; the simulated one is silent
        page.wait_for_function("document.getElementById('stat-step').textContent === '0'")
        assert page.inner_text("#queue-count") == "1 waiting"
        # The camera's native 256 px frame (not the trainee's 128 px view), shown at 2x.
        assert page.evaluate("[current.request.width, current.request.height]") == [256, 256]
        truth = read_space(out / "space").box(0)  # box the subject, as a person would
        frac = (0.2, 0.25, 0.8, 0.7) if truth is None else tuple(v / 256 for v in truth)
        dragged = drag(page, frac[:2], frac[2:])
        page.screenshot(path=str(tmp_path / "console.png"), full_page=True)
        page.click("#send-box")
        summary = flight.result(timeout=120)
    if os.environ.get("CURIOSITY_CONSOLE_SCREENSHOT"):
        shutil.copyfile(tmp_path / "console.png", os.environ["CURIOSITY_CONSOLE_SCREENSHOT"])
    assert summary["actions"][0] == "request" and summary["faults"] == []
    assert summary["accepted_replies"] == 1 and summary["rejected_replies"] == []
    (answer,) = read_jsonl(out / "annotations/answers.jsonl")
    assert answer["operator"] == "alice" and answer["visible"] and answer["step"] == 0
    np.testing.assert_allclose(answer["box"], dragged, atol=0.5)  # native pixels, kept
    assert (answer["width"], answer["height"], answer["trainee_size"]) == (256, 256, 128)
    np.testing.assert_allclose(answer["trainee_box"], np.array(dragged) / 2, atol=0.5)
    # The operator's label trained the detector (the round right after the answer), then AP.
    assert summary["training_rounds"] >= 1 and len(summary["ap"]) >= 2
    assert summary["timings"]["status"]["count"] == 2


@pytest.mark.slow
def test_not_visible_and_a_late_page_gets_the_queue(drone: Any, page: Any) -> None:
    channel, console, bg = drone
    image = view()
    dets = Detections(np.array([[50.0, 30.0, 80.0, 60.0]]), np.array([0.7]))
    status = channel.publish_status(image, 5, 60.0, dets, interactions=2, training_rounds=3, ap=0.4)
    assert bg.submit(status).result(5)
    first = bg.submit(channel.request(image, 5, 60.0, 50))
    second = bg.submit(channel.request(image, 6, 60.0, 51))
    deadline = time.monotonic() + 5
    while len(console.pending) < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    open_console(page, console.url)  # opened after both requests were sent
    wait_pending(page, 2)
    assert page.inner_text("#stat-ap") == "0.400"
    assert page.inner_text("#stat-detections") == "1"
    page.click("#not-visible")
    answer = first.result(5)
    assert not answer.visible and answer.box is None and answer.step == 5
    wait_pending(page, 1)
    page.keyboard.press("n")  # the keyboard shortcut answers the next one
    assert second.result(5).visible is False
    wait_pending(page, 0)
    assert "not visible" in page.inner_text("#message")


@pytest.mark.slow
def test_malformed_answer_refused_with_reason_then_valid_one_accepted(
    drone: Any, page: Any
) -> None:
    channel, console, bg = drone
    rejected_before = len(channel.rejected)
    asked = bg.submit(channel.request(view(96, 64), 9, 108.0, 90))
    open_console(page, console.url)
    wait_pending(page, 1)
    rid = page.evaluate("current.request.request_id")
    outside = {"version": 1, "request_id": rid, "visible": True, "box": [90, 50, 140, 80]}
    page.evaluate(f"consoleSocket.send({json.dumps(json.dumps(outside))})")
    page.wait_for_function("document.getElementById('message').className === 'bad'")
    assert "Refused: bad box" in page.inner_text("#message")
    assert "outside the 96x64 image" in page.inner_text("#message")
    page.evaluate("consoleSocket.send('not json')")
    page.wait_for_function("document.getElementById('message').textContent.includes('JSON')")
    assert page.inner_text("#queue-count") == "1 waiting"  # the request is still there
    assert not asked.done()
    dragged = drag(page, (0.1, 0.1), (0.5, 0.9))
    page.click("#send-box")
    answer = asked.result(5)
    assert answer.visible and answer.operator == "console"
    np.testing.assert_allclose(answer.box, dragged, atol=0.5)
    assert len(channel.rejected) == rejected_before  # the drone never saw the bad ones
    assert [r[0].split(":")[0] for r in console.refused[-2:]] == ["bad box", "malformed JSON"]


@pytest.mark.slow
def test_a_full_hd_frame_is_shown_whole_and_boxed_in_its_own_pixels(drone: Any, page: Any) -> None:
    """A native frame larger than the panel keeps its resolution on the canvas (the browser
    scales it down): the box dragged on it, and the detections drawn on it, are its pixels."""
    channel, console, bg = drone
    image = view(1920, 1080)
    dets = Detections(np.array([[640.0, 270.0, 960.0, 540.0]]), np.array([0.9]))
    status = channel.publish_status(
        image, 3, 36.0, dets, interactions=0, training_rounds=0, ap=None
    )
    assert bg.submit(status).result(5)
    asked = bg.submit(channel.request(image, 3, 36.0, 30))
    open_console(page, console.url)
    wait_pending(page, 1)
    sizes = "[c.width, c.height, c.getBoundingClientRect().width, c.className]"
    canvas = page.evaluate(f"(c => {sizes})(document.getElementById('request-canvas'))")
    assert canvas[:2] == [1920, 1080] and canvas[2] < 1920 and "large" in canvas[3].split()
    page.wait_for_function("document.getElementById('view-canvas').width === 1920")
    dragged = drag(page, (1 / 3, 1 / 4), (1 / 2, 1 / 2))  # the red block of view()
    page.click("#send-box")
    answer = asked.result(5)
    assert (answer.width, answer.height) == (1920, 1080)
    np.testing.assert_allclose(answer.box, dragged, atol=1.5)  # a screen px is 2 frame px
    np.testing.assert_allclose(answer.box, [640, 270, 960, 540], atol=3.0)


def tiny_space(n: int = 3, w: int = 96, h: int = 72) -> ExplorationSpace:
    views = np.stack([view(w, h) for _ in range(n)])
    boxes = np.tile([w / 3, h / 4, w / 2, h / 2], (n, 1)).astype(np.float64)
    return ExplorationSpace(
        views=views,
        boxes=boxes,
        azimuths_deg=np.arange(n) * 12.0,
        visible_fraction=np.full(n, np.nan),
    )


@pytest.mark.slow
def test_annotate_a_scene_through_the_page(tmp_path: Path, page: Any) -> None:
    scene, port = tmp_path / "scene", free_port()
    write_space(tiny_space(), scene, annotated=False)
    set_annotation(scene, 2, None, "earlier")  # answered in an earlier session: not asked again
    # A subprocess, not a thread: should the page fail, ``finally`` can stop the session,
    # which otherwise waits for its answers forever.
    cli = [sys.executable, "-c", "import sys, curiosity_cli; sys.exit(curiosity_cli.main())"]
    session = subprocess.Popen([*cli, "annotate", str(scene), "--port", str(port)])
    try:
        open_console(page, f"http://127.0.0.1:{port}/")
        wait_pending(page, 1)
        assert page.evaluate("current.request.step") == 0
        box0 = drag(page, (0.25, 0.2), (0.6, 0.55))
        page.click("#send-box")
        page.wait_for_function("current !== null && current.request.step === 2 && image")
        page.click("#not-visible")
        assert session.wait(timeout=20) == 0
    finally:
        if session.poll() is None:
            session.kill()
            session.wait()
    doc = read_document(scene)
    assert all(img["annotated"] for img in doc["images"])
    assert [img.get("annotated_by") for img in doc["images"]] == ["console", "earlier", "console"]
    space = read_space(scene)
    np.testing.assert_allclose(space.boxes[0], box0, atol=0.5)
    assert space.box(1) is None and space.box(2) is None


def test_other_sites_cannot_answer(drone: Any) -> None:
    """Cross-origin WebSockets and DNS-rebound Host names are refused; the page itself loads."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    _, console, _ = drone
    port = int(console.url.rsplit(":", 1)[1].strip("/"))
    with pytest.raises(InvalidStatus, match="403"):
        connect(f"ws://127.0.0.1:{port}/ws", origin="http://evil.example", open_timeout=5)
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request("GET", "/", headers={"Host": f"evil.example:{port}"})
    assert conn.getresponse().status == 403
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request("GET", "/")
    response = conn.getresponse()
    assert response.status == 200 and response.getheader("Content-Type").startswith("text/html")
    with connect(f"ws://127.0.0.1:{port}/ws", open_timeout=5) as ws:
        assert json.loads(ws.recv(timeout=5))["type"] == "hello"


def recv_until(ws: Any, done: Any, linger_s: float = 0.0) -> list[dict[str, Any]]:
    """The page's messages up to the first for which ``done(message)``, then any that follow
    within ``linger_s`` (10 s bounds the wait for each)."""
    seen: list[dict[str, Any]] = []
    while not seen or not done(seen[-1]):
        seen.append(json.loads(ws.recv(timeout=10)))
    with contextlib.suppress(TimeoutError):
        while linger_s > 0:
            seen.append(json.loads(ws.recv(timeout=linger_s)))
    return seen


def not_visible(request_id: str) -> str:
    return json.dumps({"version": 1, "request_id": request_id, "visible": False, "box": None})


def test_a_page_hears_its_own_answer_as_answered_not_withdrawn(drone: Any) -> None:
    """The broker echoes the console's reply back to it, perhaps before the publish returns:
    that echo must not reach the page as "withdrawn: answered by someone"."""
    from websockets.sync.client import connect

    channel, console, bg = drone
    with connect(console.url.replace("http", "ws") + "ws", open_timeout=5) as ws:
        asked = bg.submit(channel.request(view(96, 64), 11, 132.0, 110))
        rid = recv_until(ws, lambda m: m["type"] == "request")[-1]["request"]["request_id"]
        ws.send(not_visible(rid))
        assert asked.result(10).visible is False
        after = recv_until(ws, lambda m: m.get("request_id") == rid, linger_s=0.5)
    about = [m["type"] for m in after if m.get("request_id") == rid]
    assert about == ["answered"]


def test_a_request_delivered_again_after_its_answer_is_not_shown_again(drone: Any) -> None:
    """QoS 1 delivers at least once. A copy of a request that arrives after its answer (CI saw
    one 15 ms after the reply) would sit first in the page's queue, asking for a view no one
    waits for, ahead of the real next request."""
    import aiomqtt
    from websockets.sync.client import connect

    channel, console, bg = drone
    op = console.config.operator

    async def publish_again(request: dict[str, Any]) -> None:
        async with aiomqtt.Client(op.host, op.port, timeout=5) as client:
            await client.publish(op.request_topic, json.dumps(request), qos=1, timeout=5)

    with connect(console.url.replace("http", "ws") + "ws", open_timeout=5) as ws:
        asked = bg.submit(channel.request(view(96, 64), 13, 156.0, 130))
        request = recv_until(ws, lambda m: m["type"] == "request")[-1]["request"]
        rid = request["request_id"]
        ws.send(not_visible(rid))
        assert asked.result(10).visible is False
        recv_until(ws, lambda m: m["type"] == "answered" and m["request_id"] == rid)
        bg.submit(publish_again(request)).result(10)
        asked = bg.submit(channel.request(view(96, 64), 14, 168.0, 140))
        after = recv_until(ws, lambda m: m["type"] == "request", linger_s=0.5)
        shown = [m["request"]["request_id"] for m in after if m["type"] == "request"]
        assert rid not in shown and rid not in console.pending
        ws.send(not_visible(shown[0]))
        assert asked.result(10).visible is False


HOSTILE_MESSAGES = (
    b"[" * 100_000 + b"]" * 100_000,  # 200 kB of nesting: RecursionError once
    b'{"request_id": "x", "width": ' + b"9" * 5000 + b', "height": 1}',  # past int's limit
    b'{"request_id": "x", "width": 1e400, "height": 1, "image_jpeg_b64": ""}',
    b'{"request_id": ["not", "text"], "image_jpeg_b64": 5}',
    bytes(range(256)),
)


def test_hostile_broker_messages_leave_the_console_serving(drone: Any) -> None:
    """Whatever arrives on the request, status or reply topic, the console keeps bridging:
    a real request sent afterwards still reaches a page."""
    import aiomqtt
    from websockets.sync.client import connect

    channel, console, bg = drone
    op = console.config.operator

    async def publish_all() -> None:
        async with aiomqtt.Client(op.host, op.port, timeout=5) as client:
            for topic in (op.request_topic, op.status_topic, op.reply_topic):
                for payload in HOSTILE_MESSAGES:
                    await client.publish(topic, payload, qos=1, timeout=5)

    bg.submit(publish_all()).result(20)
    asked = bg.submit(channel.request(view(96, 64), 12, 144.0, 120))
    with connect(console.url.replace("http", "ws") + "ws", open_timeout=5) as ws:
        kinds: list[str] = []
        while "request" not in kinds:
            kinds.append(json.loads(ws.recv(timeout=10))["type"])
        rid = console.pending[-1]
        ws.send(json.dumps({"version": 1, "request_id": rid, "visible": False, "box": None}))
        assert asked.result(10).visible is False


def test_a_half_open_connection_leaves_no_traceback(
    drone: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """A socket that sends half a request and goes away is the peer's business: one line."""
    _, console, _ = drone
    port = int(console.url.rsplit(":", 1)[1].strip("/"))
    with caplog.at_level("INFO"):
        for partial in (b"", b"GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\n"):
            with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
                sock.sendall(partial)
        deadline = time.monotonic() + 5  # a bound: the server notices the close
        while "peer went away" not in caplog.text and time.monotonic() < deadline:
            time.sleep(0.05)
    assert "peer went away" in caplog.text
    assert "Traceback" not in caplog.text
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_status_publishing_never_raises(caplog: pytest.LogCaptureFixture) -> None:
    """A status that cannot be sent is a warning, never an exception into the flight."""
    channel = OperatorChannel(OperatorConfig(mission_id="nobroker"))  # never connected
    dets = Detections.empty()
    status = channel.publish_status(view(), 0, 0.0, dets, interactions=0, training_rounds=0, ap=0)
    with ThreadPoolExecutor(1) as pool:  # Playwright's sync API holds this thread's loop
        sent = pool.submit(asyncio.run, status).result(5)
    assert sent is False
    assert "status for step 0 not published" in caplog.text
