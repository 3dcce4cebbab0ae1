"""``curiosity scene`` end to end, and its argument errors."""

import json
import subprocess
from pathlib import Path

import cv2
import pytest

from curiosity_cli import main
from tests.support.processes import REPO, child_env, curiosity_command


def test_scene_command_writes_coco_views_and_montage(tmp_path: Path) -> None:
    out = tmp_path / "s"
    assert (
        main(
            [
                "scene",
                "--seed",
                "2",
                "--n-obs",
                "12",
                "--subject",
                "car",
                "--decoys",
                "1",
                "--size",
                "100",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    doc = json.loads((out / "annotations.json").read_text())
    assert len(doc["images"]) == 30 and doc["info"]["subject"] == "car"
    assert doc["info"]["n_obs"] == 12 and doc["info"]["decoys"] == 1
    assert cv2.imread(str(out / doc["images"][0]["file_name"])).shape == (100, 100, 3)
    sheet = cv2.imread(str(out / "montage.png"))
    assert sheet is not None and sheet.shape[0] > 500 and sheet.shape[1] > 1000


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--seed", "x"], "--seed: expected an integer"),
        (["--seed", "1", "--n-obs", "9-3"], "--n-obs"),
        (["--seed", "1", "--subject", "dragon"], "invalid choice"),
        (["--seed", "1", "--size", "4"], "image_size"),
        (["--seed", "1", "--decoys", "50"], "decoys"),
        (["--seed", "1"], "--out"),
    ],
)
def test_bad_arguments_fail_with_a_clear_message(
    args: list[str], message: str, tmp_path: Path
) -> None:
    argv = ["scene", *args] + ([] if message == "--out" else ["--out", str(tmp_path / "o")])
    proc = subprocess.run(
        curiosity_command(*argv),
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
        env=child_env(),
    )
    assert proc.returncode == 2
    assert message in proc.stderr
    assert not (tmp_path / "o").exists()
