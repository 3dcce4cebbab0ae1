"""The whole field workflow against the simulator: survey, annotate in the console, evaluate.

The survey flies the SITL orbit once; ``curiosity annotate`` serves the console, where a scripted
person in headless chromium boxes the subject of each view; ``curiosity evaluate --scenes``
then runs the paper's field protocol on the recording. Every hop is the real one (MAVLink,
MJPEG, MQTT, WebSocket, the page), as a user in the field would run it.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from curiosity_cli import main
from flight.broker import free_port
from orbit.coco import read_document, read_space
from tests.support.browser_operator import CHROMIUM, answer_requests, open_console
from tests.support.processes import REPO, child_env, curiosity_command
from trainee.boxes import iou

pytest.importorskip("playwright.sync_api")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not Path(CHROMIUM).exists(), reason="chromium not installed (scripts/install.sh --test)"
    ),
]


def test_survey_annotate_in_the_console_then_evaluate(
    tmp_path: Path, capsys: Any, page: Any
) -> None:
    survey = tmp_path / "survey"
    flags = ["--seed", "5", "--clock-rate", "12", "--settle", "0.05"]
    port = free_port()
    # Subprocesses, not threads (the browser holds this thread's event loop): should the page
    # fail, ``finally`` stops the session, which otherwise waits for its answers forever.
    run = subprocess.run(
        curiosity_command("survey", "--sitl", *flags, "--out", str(survey)),
        cwd=REPO,
        env=child_env(),
        timeout=600,
    )
    assert run.returncode == 0
    truth = read_space(survey / "sitl_truth")
    session = subprocess.Popen(
        curiosity_command("annotate", str(survey), "--port", str(port)), cwd=REPO, env=child_env()
    )
    try:
        open_console(page, f"http://127.0.0.1:{port}/")
        answered = answer_requests(page, truth, lambda: session.poll() is not None)
        assert session.wait(timeout=10) == 0
    finally:
        if session.poll() is None:
            session.kill()
            session.wait()
    assert answered == 30
    doc = read_document(survey)
    assert all(img["annotated"] and img["annotated_by"] == "console" for img in doc["images"])
    # What was drawn in the page is what the recording holds, view by view.
    recorded = read_space(survey)
    assert np.array_equal(recorded.has_subject, truth.has_subject)
    overlaps = [iou(recorded.boxes[v], truth.boxes[v]) for v in np.flatnonzero(truth.has_subject)]
    assert min(overlaps) > 0.9
    capsys.readouterr()
    out = tmp_path / "field"
    args = ["--scenes", str(survey), "--starts", "2", "--budget", "20", "--out", str(out)]
    assert main(["evaluate", "--strategies", "orbit,jump7", *args]) == 0
    results = json.loads((out / "results.json").read_text())
    for name in ("orbit", "jump7"):
        episodes = results["strategies"][name]["episodes"]
        assert [e["start_view"] for e in episodes] == [0, 15]
        assert {e["scene"] for e in episodes} == {str(survey)}
    assert "| orbit |" in capsys.readouterr().out
