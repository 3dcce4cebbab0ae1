"""Property-based fuzzing of everything that decodes a peer's bytes or a scene file: the reply
parser and the drone's reply handler, the console's MQTT and WebSocket handlers, and the scene
reader.

Each may refuse an input only with its own error, never crash, and never accept an invalid
reply. CI runs a few hundred cases per parser; ``CURIOSITY_FUZZ_EXAMPLES=10000 pytest -s
tests/test_fuzz_parsers.py`` is the longer run, and prints the figures.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from orbit.protocol import MAX_TEXT_CHARS, ReplyError, parse_reply

EXAMPLES = int(os.environ.get("CURIOSITY_FUZZ_EXAMPLES", "300"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
RID = "0b9c8d7e-6f5a-4b3c-9d2e-1f0a9b8c7d6e"

scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(min_value=-(10**400), max_value=10**400)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=80)
)
json_values = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=10), inner, max_size=5)
    ),
    max_leaves=25,
)
numbers = st.one_of(st.integers(-(10**30), 10**30), st.floats(allow_nan=True), st.integers())
replies = st.fixed_dictionaries(
    {
        "version": st.sampled_from([1, 1, 1, 2, "1", True, 1.0]),
        "request_id": st.sampled_from([RID, RID, "", "x" * 65, "a\x00b"]) | st.text(max_size=70),
        "visible": st.booleans() | json_values,
        "box": st.none() | st.lists(numbers, min_size=0, max_size=6) | json_values,
    },
    optional={"operator": st.text(max_size=80) | json_values},
)

valid_replies = st.fixed_dictionaries(
    {
        "version": st.just(1),
        "request_id": st.just(RID),
        "visible": st.just(True),
        "box": st.lists(st.floats(-1e6, 1e6), min_size=4, max_size=4),
    },
    optional={"operator": st.text(max_size=70)},
) | st.fixed_dictionaries(
    {"version": st.just(1), "request_id": st.just(RID), "visible": st.just(False)}
)


def _dumps(doc: object) -> bytes:
    try:
        return json.dumps(doc, allow_nan=True).encode("utf-8", errors="surrogatepass")
    except (ValueError, OverflowError):
        return b"[]"


def _nested(depth: int) -> bytes:
    return b"[" * depth + b"]" * depth


payloads = st.one_of(
    st.binary(max_size=6000),
    replies.map(_dumps),
    valid_replies.map(_dumps),
    json_values.map(_dumps),
    st.integers(1, 300_000).map(_nested),
    st.integers(1, 6000).map(lambda n: b'{"box": [' + b"9" * n + b", 1, 2, 3]}"),
    st.text(max_size=200).map(lambda t: t.encode("utf-8", errors="surrogatepass")),
)
seen: Counter[str] = Counter()


def _check_reply(doc: dict) -> None:
    """What an accepted reply must be: the protocol's shape, nothing else."""
    assert doc["version"] == 1 and type(doc["version"]) is int
    rid = doc["request_id"]
    assert isinstance(rid, str) and 0 < len(rid) <= MAX_TEXT_CHARS and rid.isprintable()
    assert isinstance(doc["visible"], bool)
    if doc["visible"]:
        box = doc["box"]
        assert len(box) == 4 and all(math.isfinite(float(v)) for v in box)
    else:
        assert doc.get("box") is None


@FUZZ
@given(payloads)
def test_reply_parser_refuses_only_with_its_own_error(payload: bytes) -> None:
    try:
        doc = parse_reply(payload)
    except ReplyError:
        seen["parse_reply refused"] += 1
        return
    _check_reply(doc)
    seen["parse_reply passed"] += 1


@FUZZ
@given(payloads)
def test_reply_handler_never_raises_and_accepts_nothing_unasked(payload: bytes) -> None:
    from flight.operator import OperatorChannel, OperatorConfig

    channel = OperatorChannel(OperatorConfig())
    assert channel.handle_reply(payload) is None
    assert channel.accepted == 0 and channel.rejected_count == 1
    seen["handle_reply rejected"] += 1


@FUZZ
@given(st.sampled_from(["request", "reply", "status", "other"]), payloads | replies.map(_dumps))
def test_console_mqtt_handler_never_raises(kind: str, payload: bytes) -> None:
    from flight.console import Console, ConsoleConfig

    console = Console(ConsoleConfig(max_pending=4))
    topic = {"other": "elsewhere"}.get(kind, getattr(console.config.operator, f"{kind}_topic", ""))
    console._on_mqtt(topic, payload)
    assert len(console.pending) <= 4
    seen["console messages"] += 1


class _Page:
    """The console's side of one browser page: what the handler sends it."""

    def __init__(self) -> None:
        self.sent: list[dict] = []

    async def send(self, text: str) -> None:
        self.sent.append(json.loads(text))


@FUZZ
@given(payloads | replies.map(_dumps) | valid_replies.map(_dumps))
def test_console_websocket_handler_never_raises(payload: bytes) -> None:
    """A page's answer with a request waiting for it: refused with a reason or sent; never an
    exception (which would close the page's socket with 1011)."""
    import asyncio

    from flight.console import Console, ConsoleConfig, _Waiting

    console = Console(ConsoleConfig())
    request = {"request_id": RID, "width": 128, "height": 96, "image_jpeg_b64": ""}
    console._waiting[RID] = _Waiting(request, None)
    page = _Page()
    asyncio.run(console._answer(page, payload))  # type: ignore[arg-type]
    (told,) = page.sent  # no broker here: every answer, good or bad, is refused with why
    assert told["type"] == "refused" and told["reason"]
    assert console.pending == [RID]  # still waiting: nothing was sent
    seen["console answers refused"] += 1


@FUZZ
@given(json_values | replies | st.binary(max_size=3000))
def test_scene_reader_refuses_only_with_recording_error(content: object) -> None:
    from orbit.coco import RecordingError, read_space

    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp) / "scene"
        directory.mkdir()
        data = content if isinstance(content, bytes) else _dumps({"images": content})
        (directory / "annotations.json").write_bytes(data)
        with pytest.raises(RecordingError):
            read_space(directory)
    seen["scene documents refused"] += 1


def _png_header(width: int, height: int) -> bytes:
    """A PNG of the given size whose pixel data is missing: all that a size check reads."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    signature = b"\x89PNG\r\n\x1a\n"
    return (
        signature + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")
    )


@pytest.mark.parametrize(
    ("file_name", "expected"),
    [
        ("../outside.png", "inside the scene directory"),
        ("/etc/hostname", "inside the scene directory"),
        ("images/../../outside.png", "inside the scene directory"),
        ("link.png", "resolves outside"),
        ("huge.png", "too large"),
        (["images/view_00.png"], "file_name bad"),
    ],
)
def test_scene_views_are_confined_and_bounded(
    tmp_path: Path, file_name: object, expected: str
) -> None:
    """A scene's views must lie inside its directory, and a view's pixel count is checked
    from its header before anything is decoded."""
    from orbit.coco import RecordingError, read_space

    scene = tmp_path / "scene"
    scene.mkdir()
    (tmp_path / "outside.png").write_bytes(_png_header(8, 8))
    (scene / "link.png").symlink_to(tmp_path / "outside.png")
    (scene / "huge.png").write_bytes(_png_header(5000, 5000))
    doc = {"images": [{"id": 1, "file_name": file_name, "azimuth_deg": 0.0}], "annotations": []}
    (scene / "annotations.json").write_text(json.dumps(doc))
    with pytest.raises(RecordingError, match=expected):
        read_space(scene)


@pytest.mark.parametrize(
    ("doc", "expected"),
    [
        ({"images": [{"id": [1, 2], "file_name": "a.png", "azimuth_deg": 0}]}, "id must be"),
        ({"images": [], "annotations": 7}, "'annotations' must be a list"),
        ({"images": [{"id": 1, "file_name": "a.png", "azimuth_deg": 10**400}]}, "not valid JSON"),
        ({"images": [{"id": True, "file_name": "a.png", "azimuth_deg": 0}]}, "id must be"),
    ],
)
def test_scene_documents_of_the_wrong_types_are_named(
    tmp_path: Path, doc: object, expected: str
) -> None:
    from orbit.coco import RecordingError, read_document

    (tmp_path / "annotations.json").write_text(json.dumps(doc))
    with pytest.raises(RecordingError, match=expected):
        read_document(tmp_path)


def teardown_module() -> None:
    if seen:
        print(f"\nfuzz ({EXAMPLES} examples per test), inputs handled: {dict(seen)}")
