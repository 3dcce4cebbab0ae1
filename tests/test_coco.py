"""Scene directories in COCO format: what is written, what is read back, what is refused."""

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from orbit.coco import RecordingError, read_space, set_annotation, write_space
from scenes.world import SceneConfig
from tests.support.rendering import Rendered

SCENE, SEED = SceneConfig(n_obs=(15, 20)), 4


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory: pytest.TempPathFactory, rendered: Rendered) -> Path:
    out = tmp_path_factory.mktemp("scene")
    write_space(rendered.space(SCENE, SEED), out)
    return out


def copy(scene_dir: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "scene"
    shutil.copytree(scene_dir, dst)
    return dst


def test_annotations_are_valid_coco(scene_dir: Path) -> None:
    doc = json.loads((scene_dir / "annotations.json").read_text())
    assert {"info", "images", "annotations", "categories"} <= doc.keys()
    assert doc["categories"] == [{"id": 1, "name": "subject", "supercategory": "object"}]
    ids = [img["id"] for img in doc["images"]]
    assert len(ids) == 30 and len(set(ids)) == 30
    for img in doc["images"]:
        assert (scene_dir / img["file_name"]).is_file()
        assert img["width"] == img["height"] == 128
        assert 0.0 <= img["azimuth_deg"] < 360.0
        assert 0.0 <= img["visible_fraction"] <= 1.0
    ann_ids = [a["id"] for a in doc["annotations"]]
    assert len(set(ann_ids)) == len(ann_ids)
    for ann in doc["annotations"]:
        assert ann["image_id"] in ids and ann["category_id"] == 1 and ann["iscrowd"] == 0
        x, y, w, h = ann["bbox"]
        assert w > 0 and h > 0 and x >= 0 and y >= 0 and x + w <= 128 and y + h <= 128
        assert ann["area"] == pytest.approx(w * h, abs=0.01)
    assert doc["info"]["seed"] == 4


def test_round_trip_is_lossless(scene_dir: Path, rendered: Rendered) -> None:
    original = rendered.space(SCENE, SEED)
    loaded = read_space(scene_dir)
    assert loaded.views.tobytes() == original.views.tobytes()
    assert np.allclose(loaded.boxes, original.boxes, equal_nan=True, atol=1e-3)
    assert np.allclose(loaded.azimuths_deg, original.azimuths_deg)
    assert np.allclose(loaded.visible_fraction, original.visible_fraction, atol=1e-6)
    assert loaded.metadata["subject"] == original.metadata["subject"]


def drop_last_view(doc: dict) -> None:
    gone = doc["images"].pop()["id"]
    doc["annotations"] = [a for a in doc["annotations"] if a["image_id"] != gone]


def edit(path: Path, change) -> None:
    doc = json.loads((path / "annotations.json").read_text())
    change(doc)
    (path / "annotations.json").write_text(json.dumps(doc))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (drop_last_view, None),  # one view fewer is still a valid recording
        (lambda d: d["images"][3].update(azimuth_deg=d["images"][2]["azimuth_deg"]), "duplicate"),
        (lambda d: d["images"][5].update(file_name="images/missing.png"), "missing.png"),
        (lambda d: d["annotations"][0].update(bbox=[120, 120, 40, 40]), "outside"),
        (lambda d: d["annotations"][0].update(bbox=[1, 1, -4, 5]), "size"),
        (lambda d: d["annotations"][0].update(image_id=999), "unknown image 999"),
        (lambda d: d["images"][0].pop("azimuth_deg"), "azimuth_deg"),
        (lambda d: d.update(images=[]), "images"),
    ],
)
def test_bad_recordings_are_rejected_naming_the_problem(
    scene_dir: Path, tmp_path: Path, change, message: str | None
) -> None:
    path = copy(scene_dir, tmp_path)
    edit(path, change)
    if message is None:
        assert read_space(path).n_views == 29
        return
    with pytest.raises(RecordingError, match=message):
        read_space(path)


def test_unreadable_image_and_broken_json_are_named(scene_dir: Path, tmp_path: Path) -> None:
    path = copy(scene_dir, tmp_path)
    (path / "images" / "view_07.png").write_bytes(b"not a png")
    with pytest.raises(RecordingError, match=r"view_07\.png"):
        read_space(path)
    (path / "annotations.json").write_text("{broken")
    with pytest.raises(RecordingError, match="not valid JSON"):
        read_space(path)
    with pytest.raises(RecordingError, match="missing"):
        read_space(tmp_path / "nowhere")


def test_survey_views_wait_for_annotation(scene_dir: Path, tmp_path: Path) -> None:
    """A survey's views are refused for evaluation until the operator has answered each one."""
    space = read_space(scene_dir)
    survey = tmp_path / "survey"
    write_space(replace(space, boxes=np.full_like(space.boxes, np.nan)), survey, annotated=False)
    with pytest.raises(RecordingError, match=r"30 views not annotated yet .*view_00\.png"):
        read_space(survey)
    assert read_space(survey, require_annotated=False).has_subject.sum() == 0
    doc = json.loads((survey / "annotations.json").read_text())
    for img, box in zip(doc["images"], space.boxes, strict=True):
        set_annotation(survey, img["id"], None if np.isnan(box[0]) else box, operator="test")
    loaded = read_space(survey)
    assert np.allclose(loaded.boxes, space.boxes, equal_nan=True, atol=1e-3)
    marks = json.loads((survey / "annotations.json").read_text())["images"]
    assert all(img["annotated"] and img["annotated_by"] == "test" for img in marks)


def test_bad_answer_is_refused_and_loses_nothing(scene_dir: Path, tmp_path: Path) -> None:
    path = copy(scene_dir, tmp_path)
    before = (path / "annotations.json").read_bytes()
    with pytest.raises(RecordingError, match="box for image 3 rejected"):
        set_annotation(path, 3, np.array([10.0, 10.0, 500.0, 20.0]))
    with pytest.raises(RecordingError, match="no image with id 99"):
        set_annotation(path, 99, None)
    assert (path / "annotations.json").read_bytes() == before
    set_annotation(path, 3, np.array([10.0, 12.0, 40.0, 50.0]))  # a re-answer replaces the box
    loaded = read_space(path)
    doc = json.loads((path / "annotations.json").read_text())
    view = [img["id"] for img in sorted(doc["images"], key=lambda i: i["azimuth_deg"])].index(3)
    assert np.allclose(loaded.boxes[view], [10, 12, 40, 50])
    assert len(doc["annotations"]) == len({a["image_id"] for a in doc["annotations"]})
