"""``curiosity sitl`` as a subprocess, for ``curiosity fly --sitl`` and the tests.

The flight side never imports ``sitl``: it starts ``python -m curiosity_cli sitl ...``, reads the
one JSON line of connection strings from its stdout, and talks to it over UDP, HTTP and MQTT.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flight.runtime import die_with_parent

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SitlProcessConfig:
    """How to start the simulator."""

    seed: int = 0
    """Scene seed of the simulated world."""
    clock_rate: float = 5.0
    """Sim seconds per wall second (faster than the wall for demos and tests)."""
    mqtt: tuple[str, int] | None = None
    """Broker for the simulated operator (None: no operator)."""
    mission_id: str = "mission"
    space_out: Path | None = None
    """Where the simulator writes the exploration space for AP."""
    operator_silent: bool = False
    operator_hostile: tuple[str, ...] = ()
    """Malformed replies the simulated operator sends before each real one."""
    operator_secret: str | None = field(default=None, repr=False)
    """The mission's secret the simulated operator signs with (passed in its environment)."""
    mqtt_credentials: tuple[str, str] | None = field(default=None, repr=False)
    """Username and password on the broker (passed in the environment, like the secret)."""
    fixed_camera_pitch_deg: float | None = None
    """None: the simulated camera is on a gimbal; a number: no gimbal, the camera fixed at this
    pitch (what ``--camera-pitch`` flies)."""
    px4: str | None = None
    """Fly a real autopilot instead of the kinematic vehicle: the pymavlink URL of its
    ground-station stream (PX4 SITL: udpin:0.0.0.0:14550), whose pose the camera renders from;
    the runner flies it on udpin://0.0.0.0:14540. Start PX4 first (docs/px4.md)."""
    style: str = "flat"
    """How the simulated world is photographed: flat (the paper's colours), varied (textures,
    light, haze and sensor) or mixed (either, at even odds by seed); as ``curiosity sitl``'s."""
    texture_dir: str | None = None
    """With the varied or mixed style: photographs to cut the world's textures from."""
    props: tuple[int, int] = (0, 0)
    """Range of props (pybullet's textured models: duck, teddy, r2d2, ...) in the world."""
    log_path: Path | None = None
    """The simulator's stderr (its log); None: kept only to name why it failed to start."""
    start_timeout_s: float = 90.0
    """For the JSON line (rendering the exploration space comes first)."""

    def __post_init__(self) -> None:
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if not self.clock_rate > 0:
            raise ValueError(f"clock_rate must be > 0, got {self.clock_rate}")


class SitlStartError(RuntimeError):
    """The simulator exited, or said nothing, before it was ready; the message ends with the
    last line it logged (for a refused option, its argument error)."""

    def __init__(self, message: str, status: int | None) -> None:
        super().__init__(message)
        self.status = status
        """Its exit status (2: it refused an option), None if it was still running."""


class SitlProcess:
    """A running simulator: :attr:`info` holds its connection strings."""

    def __init__(self, proc: subprocess.Popen[bytes], info: dict[str, Any]) -> None:
        self.proc, self.info = proc, info

    def kill(self) -> None:
        """Kill it outright (fault tests: the vehicle vanishes mid-mission)."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)

    def stop(self, timeout_s: float = 10.0) -> None:
        """SIGTERM, then SIGKILL if it does not exit within ``timeout_s``."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("sitl did not stop on SIGTERM; killing it")
                self.kill()


def _command(cfg: SitlProcessConfig) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "curiosity_cli",
        "sitl",
        "--seed",
        str(cfg.seed),
        "--clock-rate",
        str(cfg.clock_rate),
        "--mission-id",
        cfg.mission_id,
    ]
    if cfg.mqtt is not None:
        cmd += ["--mqtt-host", cfg.mqtt[0], "--mqtt-port", str(cfg.mqtt[1])]
    if cfg.space_out is not None:
        cmd += ["--space-out", str(cfg.space_out)]
    if cfg.operator_silent:
        cmd.append("--operator-silent")
    if cfg.operator_hostile:
        cmd += ["--operator-hostile", ",".join(cfg.operator_hostile)]
    if cfg.fixed_camera_pitch_deg is not None:
        cmd += ["--fixed-camera-pitch", str(cfg.fixed_camera_pitch_deg)]
    if cfg.px4 is not None:
        cmd += ["--px4", cfg.px4]
    cmd += ["--style", cfg.style, "--props", "{}-{}".format(*cfg.props)]
    if cfg.texture_dir is not None:
        cmd += ["--texture-dir", cfg.texture_dir]
    return cmd


def _read_line(proc: subprocess.Popen[bytes], timeout_s: float) -> bytes:
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout_s
    buf = b""
    while not buf.endswith(b"\n"):
        left = deadline - time.monotonic()
        if left <= 0:
            raise SitlStartError(f"sitl printed no connection line within {timeout_s:g} s", None)
        ready, _, _ = select.select([proc.stdout], [], [], min(left, 0.5))
        if ready:
            chunk = proc.stdout.read1(4096)  # type: ignore[attr-defined]
            if not chunk:  # its stdout closed: it is exiting
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=5)
                status = proc.poll()
                raise SitlStartError(f"sitl exited (status {status}) before it was ready", status)
            buf += chunk
    return buf


def _last_line(log_file: Any) -> str:
    """The last non-empty line the simulator logged so far."""
    log_file.flush()
    log_file.seek(0, os.SEEK_END)
    log_file.seek(max(0, log_file.tell() - 4096))
    lines = [line.strip() for line in log_file.read().decode(errors="replace").splitlines()]
    return next((line for line in reversed(lines) if line), "")


@contextlib.contextmanager
def running_sitl(cfg: SitlProcessConfig) -> Iterator[SitlProcess]:
    """Start the simulator, wait for its JSON line, stop it on exit (SitlStartError, ending
    with its last log line, if it fails to start)."""
    if cfg.log_path is not None:
        cfg.log_path.parent.mkdir(parents=True, exist_ok=True)
    with cfg.log_path.open("a+b") if cfg.log_path else tempfile.TemporaryFile() as stderr:
        sitl = _start(cfg, stderr)
        try:
            try:
                line = _read_line(sitl.proc, cfg.start_timeout_s)
            except SitlStartError as exc:
                last = _last_line(stderr)
                raise SitlStartError(f"{exc}: {last}" if last else str(exc), exc.status) from None
            sitl.info = json.loads(line.splitlines()[0])
            log.info("sitl started (pid %d): %s", sitl.proc.pid, sitl.info)
            yield sitl
        finally:
            sitl.stop()


def _start(cfg: SitlProcessConfig, stderr: Any) -> SitlProcess:
    """``curiosity sitl`` as a child logging to ``stderr``, with only this mission's secrets."""
    # Its own session: a Ctrl-C in the terminal reaches the runner only, which then still has a
    # vehicle to bring home (the runner stops the simulator after landing); and it dies with
    # the runner, however the runner ends.
    from orbit.protocol import PASSWORD_ENV, SECRET_ENV, USER_ENV

    env = {k: v for k, v in os.environ.items() if k not in (SECRET_ENV, USER_ENV, PASSWORD_ENV)}
    if cfg.operator_secret is not None:
        env[SECRET_ENV] = cfg.operator_secret
    if cfg.mqtt_credentials is not None:
        env[USER_ENV], env[PASSWORD_ENV] = cfg.mqtt_credentials
    proc = subprocess.Popen(
        _command(cfg),
        stdout=subprocess.PIPE,
        stderr=stderr,
        start_new_session=True,
        env=env,
        preexec_fn=die_with_parent,
    )
    return SitlProcess(proc, {})
