"""Start an MQTT broker on loopback for tests and the ``fly --sitl`` demo.

Two kinds, both bound to 127.0.0.1 only (a demo broker must never be reachable from the network
the drone's radio is on) and both on a random free port (so tests can run side by side). Both
take ``users`` (name -> password) and then refuse anonymous clients; :func:`start_broker`, which
the product uses, always gives them one generated user, so that another program on the laptop
cannot publish on the operator's topics:

* :class:`MosquittoBroker`: a ``mosquitto`` subprocess with a generated configuration that sets
  ``set_tcp_nodelay true`` (Nagle's algorithm otherwise adds ~40 ms to each direction of the
  request/reply round trip), logs to stdout (as root mosquitto drops to its own user and could not
  write a log file in our directory), and optionally checks a password file or serves TLS.
* :class:`EmbeddedBroker`: the pure-Python ``amqtt`` broker, run in-process on its own event loop
  in a daemon thread, so the demo needs no system package. amqtt speaks MQTT 3.1.1 only, which is
  why the operator protocol carries its correlation id in the payload instead of MQTT 5
  properties. asyncio sets TCP_NODELAY on its sockets itself. Its users are checked by
  :class:`flight.broker_auth.PasswordAuthPlugin` (amqtt's own file plugin wants argon2 hashes
  on disk).

:func:`start_broker` picks one: ``"embedded"`` falls back to mosquitto when amqtt is missing.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
import shutil
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Mapping
from dataclasses import astuple, dataclass
from pathlib import Path
from typing import Any, Literal, Protocol, Self

from flight.runtime import die_with_parent

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"
START_TIMEOUT_S = 5.0
DEMO_USER = "curiosity"
"""The one user :func:`start_broker` creates (with a fresh random password each time)."""


class BrokerError(RuntimeError):
    """The broker could not be started; the message includes what it logged."""


class Broker(Protocol):
    """What tests and the demo need from a running broker."""

    host: str
    port: int
    credentials: tuple[str, str] | None
    """``(username, password)`` of a user the broker accepts; None if it is anonymous."""

    def stop(self) -> None: ...


def _first_user(users: Mapping[str, str] | None) -> tuple[str, str] | None:
    return next(iter((users or {}).items()), None)


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port that was free a moment ago (the caller retries if another process takes it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def _wait_listening(host: str, port: int, deadline: float, alive: Any = None) -> bool:
    """Poll until a TCP connect to ``host:port`` succeeds; False if ``alive()`` turns False."""
    while time.monotonic() < deadline:
        if alive is not None and not alive():
            return False
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.2):
            return True
        time.sleep(0.02)
    return False


def add_password(password_file: Path, username: str, password: str) -> Path:
    """Add or replace ``username`` in a mosquitto password file (hashed by ``mosquitto_passwd``)."""
    tool = shutil.which("mosquitto_passwd")
    if tool is None:
        raise BrokerError("mosquitto_passwd not found (Debian package 'mosquitto')")
    password_file = Path(password_file)
    args = [tool, "-b", str(password_file), username, password]
    if not password_file.exists():
        args.insert(1, "-c")
    subprocess.run(args, check=True, capture_output=True, timeout=10)
    # mosquitto drops root privileges before reading it; it must stay readable to that user.
    password_file.chmod(0o644)
    return password_file


@dataclass(frozen=True)
class BrokerTLS:
    """Server side of TLS for :class:`MosquittoBroker`: PEM paths."""

    ca_file: Path
    cert_file: Path
    key_file: Path


class MosquittoBroker:
    """A mosquitto subprocess on ``127.0.0.1:<free port>``; a context manager that stops it.

    ``users`` (name -> password) or ``password_file`` turns anonymous access off; ``tls`` serves
    TLS instead of plain TCP. As root, mosquitto drops to user ``mosquitto`` before it reads
    these files, so they are copied into the broker's own world-readable temp directory (fine
    for a loopback test broker; a field broker keeps its key private). ``log_path`` holds
    mosquitto's stdout, which :class:`BrokerError` quotes when the broker fails to start.
    """

    def __init__(
        self,
        *,
        port: int | None = None,
        users: Mapping[str, str] | None = None,
        password_file: Path | None = None,
        tls: BrokerTLS | None = None,
        executable: str | None = None,
    ) -> None:
        self.host = LOOPBACK
        self.port = port or 0
        self._fixed_port = port is not None
        self.executable = executable or shutil.which("mosquitto") or "/usr/sbin/mosquitto"
        self._dir = Path(tempfile.mkdtemp(prefix="curiosity-mosquitto-"))
        self._dir.chmod(0o755)
        self.config_path = self._dir / "mosquitto.conf"
        self.log_path = self._dir / "mosquitto.log"
        self._proc: subprocess.Popen[bytes] | None = None
        self.password_file: Path | None = None
        self.credentials = _first_user(users)
        if password_file is not None:
            self.password_file = self._readable_copy(Path(password_file), "passwd")
        for name, secret in (users or {}).items():
            self.password_file = add_password(self._dir / "passwd", name, secret)
        self.tls = None
        if tls is not None:
            copies = [
                self._readable_copy(Path(p), f"tls_{i}.pem") for i, p in enumerate(astuple(tls))
            ]
            self.tls = BrokerTLS(*copies)

    def _readable_copy(self, path: Path, name: str) -> Path:
        target = self._dir / name
        shutil.copyfile(path, target)
        target.chmod(0o644)
        return target

    @staticmethod
    def available() -> bool:
        """Whether a mosquitto executable is installed."""
        return shutil.which("mosquitto") is not None or Path("/usr/sbin/mosquitto").exists()

    def config_text(self) -> str:
        """The generated mosquitto.conf for the current port."""
        lines = [
            f"listener {self.port} {self.host}",
            "set_tcp_nodelay true",
            "persistence false",
            "log_dest stdout",
            "log_type error",
            "log_type warning",
            "log_type notice",
        ]
        if self.password_file is not None:
            lines += ["allow_anonymous false", f"password_file {Path(self.password_file)}"]
        else:
            lines.append("allow_anonymous true")
        if self.tls is not None:
            lines += [
                f"cafile {self.tls.ca_file}",
                f"certfile {self.tls.cert_file}",
                f"keyfile {self.tls.key_file}",
            ]
        return "\n".join(lines) + "\n"

    def start(self) -> Self:
        """Start mosquitto and wait until it accepts connections (retrying a stolen port)."""
        if not Path(self.executable).exists():
            raise BrokerError(f"mosquitto not found at {self.executable}")
        attempts = 1 if self._fixed_port else 3
        for _ in range(attempts):
            if not self._fixed_port:
                self.port = free_port(self.host)
            self.config_path.write_text(self.config_text())
            self.config_path.chmod(0o644)
            with self.log_path.open("wb") as out:
                self._proc = subprocess.Popen(
                    [self.executable, "-c", str(self.config_path)],
                    stdout=out,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    preexec_fn=die_with_parent,  # a killed runner leaves no broker behind
                )
            proc = self._proc
            deadline = time.monotonic() + START_TIMEOUT_S
            alive = lambda p=proc: p.poll() is None  # noqa: E731
            if _wait_listening(self.host, self.port, deadline, alive):
                # A process that took the port first would answer too; mosquitto then exits.
                time.sleep(0.05)
                if alive():
                    log.info("mosquitto on %s:%d (pid %d)", self.host, self.port, proc.pid)
                    return self
            self._terminate()
        message = f"mosquitto did not start; its log says:\n{self.log()}"
        shutil.rmtree(self._dir, ignore_errors=True)
        raise BrokerError(message)

    def log(self) -> str:
        """What mosquitto has written so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def stop(self) -> None:
        """Terminate the broker and remove its directory; a stopped broker is not restarted."""
        self._terminate()
        shutil.rmtree(self._dir, ignore_errors=True)

    def _terminate(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=3)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=3)

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def __enter__(self) -> Self:
        return self if self.running else self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


class EmbeddedBroker:
    """amqtt on ``127.0.0.1:<free port>`` in a daemon thread with its own event loop.

    Its own loop keeps broker work from being starved by (or starving) the caller's loop, and lets
    synchronous code such as a CLI or a pytest fixture start it. Anonymous unless ``users``
    (name -> password) is given.
    """

    def __init__(self, *, port: int = 0, users: Mapping[str, str] | None = None) -> None:
        self.host = LOOPBACK
        self.port = port
        self.users = dict(users or {})
        self.credentials = _first_user(users)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._broker: Any = None

    @staticmethod
    def available() -> bool:
        """Whether amqtt is installed."""
        try:
            import amqtt.broker  # noqa: F401
        except ImportError:
            return False
        return True

    def _config(self) -> dict[str, Any]:
        # One auth plugin and nothing else: the $SYS and packet-logging plugins cost time.
        if self.users:
            plugins = {"flight.broker_auth.PasswordAuthPlugin": {"users": self.users}}
        else:
            anonymous = "amqtt.plugins.authentication.AnonymousAuthPlugin"
            plugins = {anonymous: {"allow_anonymous": True}}
        listener = {"type": "tcp", "bind": f"{self.host}:{self.port}"}
        return {"listeners": {"default": listener}, "plugins": plugins}

    def start(self) -> Self:
        """Start the broker thread; returns once the listener is bound."""
        from amqtt.broker import Broker as AmqttBroker

        # amqtt's state machine library logs every transition at INFO.
        logging.getLogger("transitions").setLevel(logging.WARNING)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(
            target=self._loop.run_forever, name="amqtt-broker", daemon=True
        )
        self._thread.start()

        async def create_and_start() -> Any:
            # Built inside its loop: amqtt creates futures at construction, bound to the
            # current loop, and shutdown would wait 5 s on one bound to the wrong loop.
            broker = AmqttBroker(self._config())
            await broker.start()
            return broker

        future = asyncio.run_coroutine_threadsafe(create_and_start(), self._loop)
        try:
            self._broker = future.result(timeout=START_TIMEOUT_S)
        except Exception as exc:
            self._stop_loop()
            raise BrokerError(f"amqtt did not start: {exc}") from exc
        server = self._broker._servers["default"].instance  # amqtt has no public accessor
        self.port = int(server.sockets[0].getsockname()[1])
        log.info("amqtt listening on %s:%d", self.host, self.port)
        return self

    def stop(self) -> None:
        """Shut the broker down and end its thread."""
        if self._loop is None:
            return
        if self._broker is not None:
            future = asyncio.run_coroutine_threadsafe(self._broker.shutdown(), self._loop)
            try:
                future.result(timeout=START_TIMEOUT_S)
            except Exception as exc:  # shutdown is best effort: the loop is stopped anyway
                log.warning("amqtt shutdown: %s", exc)
            self._broker = None
        self._stop_loop()

    def _stop_loop(self) -> None:
        loop, self._loop = self._loop, None
        if loop is None:
            return
        loop.call_soon_threadsafe(loop.stop)
        if self._thread is not None:
            self._thread.join(timeout=START_TIMEOUT_S)
        if not loop.is_running():
            loop.close()

    @property
    def running(self) -> bool:
        return self._loop is not None and self._broker is not None

    def __enter__(self) -> Self:
        return self if self.running else self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


BrokerKind = Literal["mosquitto", "embedded"]


def start_broker(kind: BrokerKind = "embedded") -> MosquittoBroker | EmbeddedBroker:
    """A started broker of ``kind`` that admits one user, :data:`DEMO_USER` with a fresh random
    password (``broker.credentials``); ``"embedded"`` uses mosquitto when amqtt is missing.

    The caller stops it (``with start_broker() as broker:`` does).
    """
    users = {DEMO_USER: secrets.token_urlsafe(18)}
    if kind == "embedded":
        if EmbeddedBroker.available():
            return EmbeddedBroker(users=users).start()
        log.warning("amqtt is not installed; the embedded broker is a mosquitto subprocess")
    elif kind != "mosquitto":
        raise ValueError(f"unknown broker kind {kind!r}")
    return MosquittoBroker(users=users).start()
