"""Round trip of a box request through the operator console, with no person in the loop.

    .venv/bin/python docs/experiments/scripts/console_rtt.py [mosquitto] [embedded]

drone (OperatorChannel.request) -> MQTT -> console server -> WebSocket -> the page in headless
chromium, patched to answer each request at once -> back the same way. Prints the median and
the maximum over 35 requests (the first 5 of 40 are warm-up), per broker: the console's own
overhead on top of the person's answer time.
"""

from __future__ import annotations

import asyncio
import statistics
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from playwright.sync_api import sync_playwright

from flight.broker import start_broker
from flight.console import ConsoleConfig, console_thread
from flight.operator import OperatorChannel, OperatorConfig

AUTO_ANSWER = """
const original = onMessage;
window.onMessage = (msg) => {
  original(msg);
  if (msg.type === "request") consoleSocket.send(JSON.stringify({version: 1,
    request_id: msg.request.request_id, visible: true, box: [10, 10, 60, 50]}));
}; 0;
"""


async def latencies(op: OperatorConfig, image: np.ndarray, n: int) -> list[float]:
    async with OperatorChannel(op) as channel:
        return [(await channel.request(image, i, 0.0, i, timeout_s=5)).latency_s for i in range(n)]


def main(kinds: list[str]) -> None:
    image = np.zeros((128, 128, 3), np.uint8)
    image[20:60, 30:90] = (200, 50, 50)
    for kind in kinds:
        with start_broker(kind) as broker, sync_playwright() as p:
            op = OperatorConfig(host=broker.host, port=broker.port, mission_id="rtt")
            with console_thread(ConsoleConfig(operator=op, port=0)) as console:
                browser = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True)
                page = browser.new_page()
                page.goto(console.url)
                page.wait_for_selector("#link.ok")
                page.evaluate(AUTO_ANSWER)
                with ThreadPoolExecutor(1) as pool:  # Playwright's sync API holds this loop
                    lat = pool.submit(asyncio.run, latencies(op, image, 40)).result(60)[5:]
                browser.close()
        print(
            f"{kind}: console round trip median {statistics.median(lat) * 1e3:.1f} ms, "
            f"max {max(lat) * 1e3:.1f} ms over {len(lat)} requests (128x128 JPEG)"
        )


if __name__ == "__main__":
    main(sys.argv[1:] or ["mosquitto", "embedded"])
