"""The operator channel against real brokers: round trip, timeouts, hostile replies, auth, TLS,
loopback binding, and annotations that survive kill -9.

Every broker here is started by the tests (mosquitto subprocess, and amqtt in-process when
installed; the shared ones are tests/conftest.py's) on 127.0.0.1 and a random port; every await
is bounded by a timeout.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from flight import operator as op
from flight.annotations import AnnotationLog
from flight.broker import BrokerTLS, EmbeddedBroker, MosquittoBroker, start_broker
from flight.operator import OperatorAnswer, OperatorChannel, OperatorConfig, OperatorTimeout
from sitl.operator import HOSTILE_VARIANTS, SimulatedOperator, SimulatedOperatorConfig
from tests.support.aio import run
from tests.support.processes import REPO, child_env

W, H = 320, 240
TRUTH: dict[int, list[float] | None] = {7: [100.0, 60.0, 200.0, 120.0], 8: None}


def view(seed: int = 0) -> np.ndarray:
    """A smooth synthetic view (compresses like a rendered one: 6 KB as JPEG)."""
    rng = np.random.default_rng(seed)
    image = np.zeros((H, W, 3), np.uint8)
    image[..., 0] = np.linspace(0, 255, W, dtype=np.uint8)[None, :]
    image[..., 1] = np.linspace(0, 255, H, dtype=np.uint8)[:, None]
    image[60:120, 100:200] = rng.integers(0, 255, 3, dtype=np.uint8)
    return image


def configs(port: int, mission: str, **sim: Any) -> tuple[OperatorConfig, SimulatedOperatorConfig]:
    return (
        OperatorConfig(port=port, mission_id=mission, timeout_s=3.0),
        SimulatedOperatorConfig(port=port, mission_id=mission, **sim),
    )


async def wait_until(condition: Any, timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.01)


def test_config_topics_and_validation() -> None:
    cfg = OperatorConfig(mission_id="m7")
    assert (cfg.request_topic, cfg.reply_topic) == ("curiosity/m7/request", "curiosity/m7/reply")
    assert OperatorConfig(prefix="x/y").reply_topic == "x/y/reply"
    assert SimulatedOperatorConfig(mission_id="m7").request_topic == cfg.request_topic
    for bad in ({"qos": 3}, {"prefix": "a/+/"}, {"timeout_s": 0.0}):
        with pytest.raises(ValueError):
            OperatorConfig(**bad)
    with pytest.raises(op.ReplyError, match="malformed JSON"):
        op.parse_reply(b"\xff\xfe")
    with pytest.raises(op.ReplyError, match="four numbers"):
        op.parse_reply(b'{"version":1,"request_id":"r","visible":true,"box":[true,1,2,3]}')


def test_round_trip_latency(broker: Any) -> None:
    cfg, sim = configs(broker.port, "rt")

    async def main() -> list[OperatorAnswer]:
        async with SimulatedOperator(sim, TRUTH.get) as human, OperatorChannel(cfg) as channel:
            answers = []
            for step in range(30):
                answers.append(await channel.request(view(), step, 12.0 * step, 7 + step % 2))
            assert human.requests == [7 + s % 2 for s in range(30)]
            assert channel.rejected == []
            return answers

    answers = run(main())
    for step, answer in enumerate(answers):
        assert (answer.step, answer.frame_id, answer.operator) == (step, 7 + step % 2, "simulated")
        if step % 2 == 0:
            assert answer.visible
            np.testing.assert_allclose(answer.box, TRUTH[7])
        else:
            assert not answer.visible and answer.box is None
    latencies = sorted(a.latency_s for a in answers)
    median = statistics.median(latencies)
    jpeg_kb = len(op.encode_jpeg(view())) / 1024
    print(
        f"\n{type(broker).__name__}: {jpeg_kb:.1f} KB JPEG request, QoS 1 round trip "
        f"median {median * 1e3:.2f} ms, max {latencies[-1] * 1e3:.2f} ms over {len(answers)}"
    )
    assert median < 0.05, "TCP_NODELAY should keep loopback round trips to a few ms"


def test_noisy_operator_box_stays_valid(mosquitto: MosquittoBroker) -> None:
    cfg, sim = configs(mosquitto.port, "noise", noise_px=3.0, seed=4)

    async def main() -> OperatorAnswer:
        async with SimulatedOperator(sim, TRUTH.get), OperatorChannel(cfg) as channel:
            return await channel.request(view(), 0, 0.0, 7)

    answer = run(main())
    assert answer.box is not None
    assert np.abs(answer.box - np.array(TRUTH[7])).max() < 15.0
    assert not np.allclose(answer.box, TRUTH[7])


def test_silent_operator_times_out(mosquitto: MosquittoBroker) -> None:
    cfg, sim = configs(mosquitto.port, "silent", refusal_rate=1.0)

    async def main() -> None:
        async with SimulatedOperator(sim, TRUTH.get) as human, OperatorChannel(cfg) as channel:
            start = time.monotonic()
            with pytest.raises(OperatorTimeout) as info:
                await channel.request(view(), 3, 0.0, 7, timeout_s=0.3)
            assert 0.3 <= time.monotonic() - start < 1.0
            assert channel.pending == 0 and human.refused == 1
            assert info.value.timeout_s == 0.3

    run(main())


def test_late_reply_rejected_then_next_request_answered(mosquitto: MosquittoBroker) -> None:
    cfg, sim = configs(mosquitto.port, "late", latency_s=0.3)

    async def main() -> None:
        async with SimulatedOperator(sim, TRUTH.get), OperatorChannel(cfg) as channel:
            with pytest.raises(OperatorTimeout):
                await channel.request(view(), 0, 0.0, 7, timeout_s=0.1)
            await wait_until(lambda: channel.rejected)
            assert channel.rejected[0][0].startswith(op.REJECT_LATE)
            answer = await channel.request(view(), 1, 0.0, 7, timeout_s=2.0)
            assert answer.visible and answer.latency_s >= 0.3
            assert channel.accepted == 1 and len(channel.rejected) == 1

    run(main())


EXPECTED = {
    "unknown_id": (op.REJECT_UNKNOWN, ""),
    "bad_json": (op.REJECT_JSON, ""),
    "not_object": (op.REJECT_JSON, "not an object"),
    "wrong_version": (op.REJECT_FIELD, "version"),
    "wrong_types": (op.REJECT_FIELD, "visible"),
    "nan": (op.REJECT_JSON, "NaN"),
    "infinite": (op.REJECT_JSON, "out of range"),
    "outside": (op.REJECT_BOX, "outside"),
    "negative_size": (op.REJECT_BOX, "non-positive size"),
    "missing_box": (op.REJECT_BOX, "no box"),
    "box_when_invisible": (op.REJECT_BOX, "visible is false"),
    "deep_nesting": (op.REJECT_JSON, "nested too deep"),
    "long_number": (op.REJECT_JSON, "3000 digits"),
    "huge_number": (op.REJECT_JSON, "401 digits"),
    "bad_operator": (op.REJECT_FIELD, "operator"),
    "duplicate": (op.REJECT_DUPLICATE, ""),
}


def test_hostile_replies_rejected_valid_one_accepted(
    broker: Any, caplog: pytest.LogCaptureFixture
) -> None:
    assert set(EXPECTED) == set(HOSTILE_VARIANTS)
    cfg, sim = configs(broker.port, "hostile", hostile=HOSTILE_VARIANTS)

    async def main() -> tuple[OperatorAnswer, list[tuple[str, str]]]:
        async with SimulatedOperator(sim, TRUTH.get), OperatorChannel(cfg) as channel:
            answer = await channel.request(view(), 5, 90.0, 7)
            await wait_until(lambda: len(channel.rejected) == len(HOSTILE_VARIANTS))
            await asyncio.sleep(0.05)  # nothing more may arrive
            assert channel.accepted == 1
            return answer, list(channel.rejected)

    with caplog.at_level(logging.WARNING, logger="flight.operator"):
        answer, rejected = run(main())
    np.testing.assert_allclose(answer.box, TRUTH[7])
    assert answer.operator == "simulated"
    assert len(rejected) == len(HOSTILE_VARIANTS)
    for (reason, excerpt), variant in zip(rejected, HOSTILE_VARIANTS, strict=True):
        prefix, detail = EXPECTED[variant]
        assert reason.startswith(prefix) and detail in reason, (variant, reason)
        assert excerpt
    warnings = [r for r in caplog.records if "rejected operator reply" in r.getMessage()]
    assert len(warnings) == len(HOSTILE_VARIANTS)


def _auth_round_trip(port: int, username: str, password: str) -> None:
    """A request answered with the right credentials; the wrong ones, or none, refused."""

    async def main() -> None:
        good = {"username": username, "password": password}
        cfg = OperatorConfig(port=port, mission_id="auth", timeout_s=3.0, **good)
        sim = SimulatedOperatorConfig(port=port, mission_id="auth", **good)
        async with SimulatedOperator(sim, TRUTH.get), OperatorChannel(cfg) as channel:
            assert (await channel.request(view(), 0, 0.0, 7)).visible
        for creds in ({"username": username, "password": password + "x"}, {}):
            bad = OperatorConfig(port=port, mission_id="auth", connect_timeout_s=3.0, **creds)
            with pytest.raises(op.OperatorError, match="cannot connect"):
                async with OperatorChannel(bad):
                    pass

    run(main())


def test_password_auth() -> None:
    if not MosquittoBroker.available() or shutil.which("mosquitto_passwd") is None:
        pytest.skip("mosquitto_passwd is not installed (Debian package 'mosquitto')")
    with MosquittoBroker(users={"pilot": "hunter2"}) as secured:
        _auth_round_trip(secured.port, "pilot", "hunter2")


@pytest.mark.parametrize("kind", ["embedded", "mosquitto"])
def test_the_brokers_the_project_starts_require_credentials(kind: str) -> None:
    available = EmbeddedBroker.available() if kind == "embedded" else MosquittoBroker.available()
    if not available or (kind == "mosquitto" and shutil.which("mosquitto_passwd") is None):
        pytest.skip(f"{kind} is not installed")
    with start_broker(kind) as demo:  # type: ignore[arg-type]
        assert demo.running and listening_addresses(demo.port)
        assert demo.credentials is not None
        _auth_round_trip(demo.port, *demo.credentials)
    assert not demo.running


def make_tls(directory: Path) -> BrokerTLS:
    """A throwaway CA and a server certificate for 127.0.0.1 (EC keys: fast to make)."""

    def ssl(*args: str) -> None:
        subprocess.run(
            ["openssl", *args], cwd=directory, check=True, capture_output=True, timeout=20
        )

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    ssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "1", "-subj", "/CN=ca")
    ssl("req", *ec, "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=127.0.0.1")
    (directory / "ext.cnf").write_text("subjectAltName=IP:127.0.0.1\n")
    sign = "x509 -req -in server.csr -CA ca.pem -CAkey ca.key -CAcreateserial -out server.pem"
    ssl(*sign.split(), "-days", "1", "-extfile", "ext.cnf")
    return BrokerTLS(directory / "ca.pem", directory / "server.pem", directory / "server.key")


def test_tls(tmp_path: Path) -> None:
    if not MosquittoBroker.available() or shutil.which("openssl") is None:
        pytest.skip("needs mosquitto and openssl")
    tls = make_tls(tmp_path)

    async def main(port: int) -> None:
        cfg = OperatorConfig(port=port, mission_id="tls", tls_ca_file=tls.ca_file, timeout_s=3.0)
        sim = SimulatedOperatorConfig(port=port, mission_id="tls", tls_ca_file=str(tls.ca_file))
        async with SimulatedOperator(sim, TRUTH.get), OperatorChannel(cfg) as channel:
            assert (await channel.request(view(), 0, 0.0, 7)).visible
        with pytest.raises(op.OperatorError):  # plain TCP to a TLS listener
            async with OperatorChannel(OperatorConfig(port=port, connect_timeout_s=1.0)):
                pass

    with MosquittoBroker(tls=tls) as secured:
        run(main(secured.port))


def listening_addresses(port: int) -> set[str]:
    """Local addresses (hex, as in /proc/net/tcp*) of sockets listening on ``port``."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(table):
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            address, hex_port = fields[1].split(":")
            if fields[3] == "0A" and int(hex_port, 16) == port:
                found.add(address)
    return found


def test_brokers_bind_loopback_only(broker: Any) -> None:
    if not os.path.exists("/proc/net/tcp"):
        pytest.skip("needs Linux /proc/net/tcp")
    addresses = listening_addresses(broker.port)
    assert addresses, f"nothing listens on {broker.port}"
    loopback = {"0100007F", "00000000000000000000000001000000"}  # 127.0.0.1 and ::1
    assert addresses <= loopback, f"broker listens beyond loopback: {addresses}"


CHILD = """
import asyncio, sys
import numpy as np
from flight.annotations import AnnotationLog
from flight.operator import OperatorChannel, OperatorConfig

async def main(port, directory):
    log = AnnotationLog(directory)
    cfg = OperatorConfig(port=port, mission_id="kill", timeout_s=5.0)
    async with OperatorChannel(cfg) as channel:
        for step in range(len(log), 100000):
            image = np.full((96, 128, 3), step % 251, np.uint8)
            answer = await channel.request(image, step, (7.5 * step) % 360, step % 4)
            log.record(answer, image)
            print(answer.request_id, flush=True)

asyncio.run(main(int(sys.argv[1]), sys.argv[2]))
"""
KILL_TRUTH = {0: [10.0, 10.0, 60.0, 50.0], 1: None, 2: [0.0, 0.0, 128.0, 96.0], 3: [5, 6, 7, 8]}


def test_annotations_survive_kill9(mosquitto: MosquittoBroker, tmp_path: Path) -> None:
    sim = SimulatedOperatorConfig(port=mosquitto.port, mission_id="kill", check_image=False)

    async def main() -> list[str]:
        async with SimulatedOperator(sim, KILL_TRUTH.get):
            cmd = [sys.executable, "-c", CHILD, str(mosquitto.port), str(tmp_path)]
            pipe = asyncio.subprocess.PIPE
            child = await asyncio.create_subprocess_exec(
                *cmd, cwd=REPO, env=child_env(), stdout=pipe
            )
            assert child.stdout is not None
            accepted = []
            try:
                while len(accepted) < 25:
                    line = await asyncio.wait_for(child.stdout.readline(), 10.0)
                    assert line, "child exited early"
                    accepted.append(line.decode().strip())
            finally:
                child.send_signal(signal.SIGKILL)  # mid-stream: it is still asking
                rest, _ = await asyncio.wait_for(child.communicate(), 5.0)
            accepted += rest.decode().split()
            assert child.returncode == -signal.SIGKILL
            return accepted

    accepted = run(main(), timeout=25.0)
    restored = AnnotationLog(tmp_path)  # reopening recovers
    ids = [e["request_id"] for e in restored.entries]
    assert ids[: len(accepted)] == accepted and len(ids) - len(accepted) <= 1
    coco = json.loads((tmp_path / "annotations" / "annotations.json").read_text())
    assert [img["request_id"] for img in coco["images"]] == ids
    for entry, img in zip(restored.entries, coco["images"], strict=True):
        picture = cv2.imread(str(tmp_path / "annotations" / img["file_name"]))
        assert picture is not None and picture.shape == (96, 128, 3)
        truth = KILL_TRUTH[entry["frame_id"]]
        assert entry["box"] == (None if truth is None else [float(v) for v in truth])
    visible = [e for e in restored.entries if e["visible"]]
    assert len(coco["annotations"]) == len(visible)


def make_answer(step: int, box: list[float] | None) -> OperatorAnswer:
    array = None if box is None else np.array(box)
    # request_id, visible, box, latency_s, step, azimuth_deg, frame_id, width, height
    return OperatorAnswer(
        f"req-{step}", box is not None, array, 0.01, step, 30.0 * step, step, W, H
    )


def test_recover_rebuilds_coco_from_answers(tmp_path: Path) -> None:
    from orbit.coco import read_space

    store = AnnotationLog(tmp_path)
    store.record(make_answer(0, [10.0, 20.0, 110.0, 90.0]), view(0))
    stale = store.annotations_path.read_bytes()
    store.record(make_answer(1, None), view(1))
    store.record(
        make_answer(2, [-0.5, 0.0, 320.4, 240.0]), view(2)
    )  # overhang clipped, as validate_box
    # Killed between the answers.jsonl line and the COCO rewrite, twice, and mid-line once:
    store.annotations_path.write_bytes(stale)
    with store.answers_path.open("a") as f:
        f.write('{"version": 1, "request_id": "torn')
    restored = AnnotationLog(tmp_path)
    assert [e["request_id"] for e in restored.entries] == ["req-0", "req-1", "req-2"]
    assert store.answers_path.read_text().endswith("}\n")
    space = read_space(tmp_path / "annotations")  # orbit.coco reads it as a scene
    assert space.n_views == 3
    np.testing.assert_allclose(space.box(0), [10, 20, 110, 90])
    assert space.box(1) is None
    np.testing.assert_allclose(space.box(2), [0, 0, 320, 240])
    restored.record(make_answer(3, [1.0, 1.0, 5.0, 5.0]), view(3))
    assert len(AnnotationLog(tmp_path)) == 4
    with pytest.raises(ValueError):
        restored.record(make_answer(4, [1.0, 1.0, 5.0, 5.0]), view(0)[:100])


def test_the_annotation_log_keeps_the_native_frame_and_its_pixels(
    mosquitto: MosquittoBroker, tmp_path: Path
) -> None:
    """A 1280x720 frame goes to the operator as it is; the answer's box, in its pixels, is kept
    with the frame, undownsampled, beside the box the trainee's 128 px view got."""
    from orbit.space import trainee_view

    native = [700.0, 250.0, 900.0, 500.0]
    cfg, sim = configs(mosquitto.port, "native")
    frame = np.zeros((720, 1280, 3), np.uint8)
    frame[250:500, 700:900] = (200, 40, 40)

    async def main() -> OperatorAnswer:
        async with SimulatedOperator(sim, {3: native}.get), OperatorChannel(cfg) as channel:
            return await channel.request(frame, 0, 0.0, 3)

    answer = run(main())
    assert (answer.width, answer.height) == (1280, 720)
    np.testing.assert_allclose(answer.box, native)
    view_, box = trainee_view(frame, answer.box)
    store = AnnotationLog(tmp_path)
    store.record(answer, frame, trainee={"size": 128, "box": box})
    (entry,) = AnnotationLog(tmp_path).entries  # as reopened from disk
    assert (entry["width"], entry["height"], entry["box"]) == (1280, 720, native)
    k = 128 / 720  # the centred 720 px square from x = 280, at 128 px
    expected = [(700 - 280) * k, 250 * k, (900 - 280) * k, 500 * k]
    assert entry["trainee_size"] == 128
    np.testing.assert_allclose(entry["trainee_box"], expected, atol=1e-3)
    stored = cv2.imread(str(tmp_path / "annotations" / entry["file_name"]))
    assert stored is not None and stored.shape == (720, 1280, 3)
    assert view_.shape == (128, 128, 3)
    with pytest.raises(ValueError, match="1280x720 image, frame is 128x128"):
        store.record(answer, view_)  # the answer is for the native frame, not the view


def test_a_broker_restart_is_ridden_through_by_both_sides() -> None:
    """The broker goes away mid-mission and comes back on the same port: the channel and the
    simulated operator reconnect by themselves, and a request made during the outage is
    published again and answered once the broker is back."""
    from flight.broker import free_port

    port = free_port()
    _, sim = configs(port, "restart")
    cfg = OperatorConfig(port=port, mission_id="restart", timeout_s=15.0)
    first = MosquittoBroker(port=port).start()

    async def main() -> tuple[OperatorAnswer, OperatorAnswer, int]:
        async with SimulatedOperator(sim, TRUTH.get) as human, OperatorChannel(cfg) as channel:
            before = await channel.request(view(), 0, 0.0, 7)
            first.stop()  # the broker dies
            await wait_until(lambda: channel.outages == 1, timeout=10.0)
            asked = asyncio.create_task(channel.request(view(), 1, 12.0, 7))
            await asyncio.sleep(0.5)  # the request waits: nothing to publish to
            with MosquittoBroker(port=port):  # back, on the same port
                after = await asked
            return before, after, len(human.requests)

    try:
        before, after, seen = run(main(), timeout=60.0)
    finally:
        first.stop()
    assert before.visible and after.visible and after.step == 1
    np.testing.assert_allclose(after.box, TRUTH[7])
    assert seen == 2


def test_an_operator_back_after_the_drone_still_gets_the_waiting_request() -> None:
    """After an outage the drone may reconnect before the operator does: the request it sends
    again at once is then lost (a restarted broker keeps no sessions), so it sends it again a
    few times over the next seconds; the operator answers the first copy it sees, once."""
    from flight.broker import free_port

    port = free_port()
    _, sim = configs(port, "late")
    cfg = OperatorConfig(port=port, mission_id="late", timeout_s=15.0)
    first = MosquittoBroker(port=port).start()

    async def main() -> tuple[OperatorAnswer, int, int]:
        async with OperatorChannel(cfg) as channel:
            asked = asyncio.create_task(channel.request(view(), 3, 36.0, 7))
            await asyncio.sleep(0.2)  # sent; nobody listens yet
            first.stop()
            await wait_until(lambda: channel.outages == 1, timeout=10.0)
            with MosquittoBroker(port=port):
                await wait_until(lambda: channel._session.client is not None, timeout=10.0)
                await asyncio.sleep(0.3)  # the drone's first copy has gone out, unheard
                async with SimulatedOperator(sim, TRUTH.get) as late:
                    answer = await asked
                    await asyncio.sleep(4.5)  # the remaining copies arrive and are ignored
                    return answer, len(late.requests), late.replies_sent

    try:
        answer, seen, sent = run(main(), timeout=60.0)
    finally:
        first.stop()
    assert answer.visible and answer.step == 3
    assert seen == 1 and sent == 1  # one request taken up, one answer, however many copies


def test_a_request_goes_out_once_when_no_outage_came(mosquitto: MosquittoBroker) -> None:
    """The copies after a reconnect are for an operator who lost the broker too. Without an
    outage there is nobody to catch up, and each copy reaches the operator after the original
    (CI saw one arrive just after its answer)."""
    import aiomqtt

    cfg = OperatorConfig(port=mosquitto.port, mission_id="once", timeout_s=3.5)
    copies: list[str] = []

    async def main() -> None:
        async with aiomqtt.Client("127.0.0.1", mosquitto.port, timeout=5) as listener:
            await listener.subscribe(cfg.request_topic, qos=1, timeout=5)

            async def count() -> None:
                async for message in listener.messages:
                    copies.append(json.loads(bytes(message.payload))["request_id"])

            counting = asyncio.create_task(count())
            async with OperatorChannel(cfg) as channel:
                with pytest.raises(OperatorTimeout):  # 3.5 s: past the copies at 1 and 3 s
                    await channel.request(view(), 0, 0.0, 7)
            counting.cancel()

    run(main(), timeout=30.0)
    assert len(copies) == 1


def test_without_the_missions_secret_no_reply_is_accepted(mosquitto: MosquittoBroker) -> None:
    """A client on the broker that lacks the mission's secret cannot train the drone: its
    replies (unsigned, or signed with another secret) are refused; the operator's are not."""
    import json

    import aiomqtt

    from orbit.protocol import REJECT_AUTH, signed

    cfg = OperatorConfig(port=mosquitto.port, mission_id="auth", timeout_s=2.0, secret="s3cret")
    _, sim = configs(mosquitto.port, "auth", secret="s3cret")

    async def intruder_answers(channel: OperatorChannel) -> None:
        async with aiomqtt.Client("127.0.0.1", mosquitto.port) as intruder:
            await intruder.subscribe(cfg.request_topic, qos=1)
            async for message in intruder.messages:
                request = json.loads(message.payload)
                reply = {"version": 1, "request_id": request["request_id"], "visible": True,
                         "box": [1.0, 1.0, 50.0, 50.0], "operator": "intruder"}  # fmt: skip
                for forged in (reply, signed(reply, "guessed"), {**reply, "mac": "00" * 32}):
                    await intruder.publish(cfg.reply_topic, json.dumps(forged), qos=1)
                return

    async def main() -> tuple[OperatorAnswer | None, OperatorAnswer, OperatorChannel]:
        async with OperatorChannel(cfg) as channel:
            task = asyncio.create_task(intruder_answers(channel))
            await asyncio.sleep(0.3)  # the intruder is subscribed
            with pytest.raises(OperatorTimeout):
                await channel.request(view(), 0, 0.0, 7, timeout_s=1.5)
            await task
            intruded = channel.accepted
            async with SimulatedOperator(sim, TRUTH.get):
                answer = await channel.request(view(), 1, 12.0, 7)
            return intruded, answer, channel

    intruded, answer, channel = run(main())
    assert intruded == 0
    assert answer.operator == "simulated" and channel.accepted == 1
    reasons = [reason for reason, _ in channel.rejected]
    assert len(reasons) == 3 and all(r.startswith(REJECT_AUTH) for r in reasons)
