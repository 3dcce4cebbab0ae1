"""Fixtures shared by the test files: MQTT brokers, the SITL, rendered scenes, the browser.

Product code is imported inside the fixtures, never at the top of this file, so that one module
that fails to import fails the tests that use it rather than every test of the suite.

- ``mosquitto``, ``embedded``: a mosquitto subprocess and an in-process amqtt broker on
  127.0.0.1 and a random port, one of each for the whole session (skipped when not installed).
  ``broker`` runs a test once on each; ``demo_broker`` is the broker ``start_broker("embedded")``
  gives (amqtt, or mosquitto where amqtt is missing). Tests keep apart by their mission ids.
- ``start_sitl``: starts ``curiosity sitl`` subprocesses for one test, all stopped at teardown.
- ``rendered``: procedural scenes rendered once per session, by (SceneConfig, seed).
- ``browser``, ``page``: headless chromium driven by Playwright. The browser is per module:
  while Playwright's sync API is open it holds the main thread's event loop, so it must not
  outlive the module that needs it (``asyncio.run`` there has to run in another thread).

Tests that start the SITL, fly through MAVSDK, drive the browser, train for real or otherwise
take more than about 5 s are marked ``slow``: ``pytest -m "not slow"`` is the quick pass, and
plain ``pytest`` (CI) runs everything.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from tests.support.rendering import Rendered

if TYPE_CHECKING:
    from flight.broker import EmbeddedBroker, MosquittoBroker
    from flight.sitl_process import SitlProcess


# -- MQTT brokers --------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def mosquitto() -> Iterator[MosquittoBroker]:
    from flight.broker import MosquittoBroker

    if not MosquittoBroker.available():
        pytest.skip("mosquitto is not installed (apt-get install -y mosquitto)")
    with MosquittoBroker() as broker:
        yield broker


@pytest.fixture(scope="session")
def embedded() -> Iterator[EmbeddedBroker]:
    from flight.broker import EmbeddedBroker

    if not EmbeddedBroker.available():
        pytest.skip("amqtt is not installed")
    with EmbeddedBroker() as broker:
        yield broker


@pytest.fixture(params=["mosquitto", "embedded"])
def broker(request: pytest.FixtureRequest) -> Any:
    """Each kind of broker in turn."""
    return request.getfixturevalue(request.param)


@pytest.fixture(scope="session")
def demo_broker(request: pytest.FixtureRequest) -> Any:
    """The broker the demo starts: amqtt in-process, mosquitto where amqtt is not installed."""
    from flight.broker import EmbeddedBroker

    return request.getfixturevalue("embedded" if EmbeddedBroker.available() else "mosquitto")


# -- the SITL ------------------------------------------------------------------------------------
@pytest.fixture()
def start_sitl() -> Iterator[Callable[..., SitlProcess]]:
    """``start_sitl(**SitlProcessConfig fields)``: a running ``curiosity sitl`` subprocess.

    Each one is stopped when the test ends, however it ends; a test may also kill or freeze its
    own (``sitl.kill()``, ``sitl.proc.send_signal``).
    """
    from flight.sitl_process import SitlProcessConfig, running_sitl

    with contextlib.ExitStack() as running:

        def start(**config: Any) -> SitlProcess:
            return running.enter_context(running_sitl(SitlProcessConfig(**config)))

        yield start


# -- rendered scenes -----------------------------------------------------------------------------
@pytest.fixture(scope="session")
def rendered() -> Rendered:
    """Scenes rendered once for the whole session (see tests.support.rendering)."""
    return Rendered()


# -- the browser ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Debian's chromium, headless, driven by Playwright (skipped where either is missing)."""
    from tests.support.browser_operator import CHROMIUM

    sync_api = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("chromium not installed (scripts/install.sh --test)")
    with sync_api.sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, headless=True)
        yield chromium
        chromium.close()


@pytest.fixture()
def page(browser: Any) -> Iterator[Any]:
    """A fresh page of the module's browser, the size of a laptop screen."""
    page = browser.new_page(viewport={"width": 1180, "height": 720})
    yield page
    page.close()
