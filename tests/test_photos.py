"""Real photographs: their readers, the square views cut from them, the real-image trunk, and
the base model on them (the photos are read from shared/data; tests skip where it is absent)."""

import json
import subprocess

import cv2
import numpy as np
import pytest
import torch

from tests.support.processes import SHARED, child_env, curiosity_command
from trainee.backbone import Backbone
from trainee.boxes import iou_matrix
from trainee.detector import Detections
from trainee.fast import CenterNetConfig, CenterNetDetector
from trainee.metrics import multi_object_ap
from trainee.photos import Photo, PhotoError, photo_views, read_csv_boxes, read_yolo, square_view
from trainee.weights import BUILTIN, TRUNK, WeightsError, load_trunk, save_centernet

DATA = SHARED / "data"
RING = DATA / "rings" / "dino_ring"
needs_photos = pytest.mark.skipif(
    not (DATA / "coco128").is_dir(), reason=f"real photographs not found under {DATA}"
)


def test_a_square_window_maps_boxes_with_the_pixels() -> None:
    image = np.zeros((100, 200, 3), np.uint8)
    image[20:60, 120:180] = 255  # a white object at x 120-180, y 20-60
    photo = Photo("p", image, np.array([[120.0, 20.0, 180.0, 60.0], [0.0, 0.0, 10.0, 10.0]]))
    view, boxes = square_view(photo, (100.0, 0.0, 100.0), 50)
    assert view.shape == (50, 50, 3)
    assert boxes.shape == (1, 4)  # the corner box lies outside the window: dropped
    np.testing.assert_allclose(boxes[0], [10, 10, 40, 30])
    ys, xs = np.nonzero(view[..., 0] > 127)
    np.testing.assert_allclose([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], boxes[0], atol=1)


def test_letterboxed_and_cropped_views_keep_their_objects() -> None:
    image = np.zeros((120, 240, 3), np.uint8)
    image[40:80, 100:140] = 200
    photo = Photo("p", image, np.array([[100.0, 40.0, 140.0, 80.0]]))
    views, boxes = photo_views([photo], 64, 3, np.random.default_rng(0))
    assert views.shape == (4, 64, 64, 3)
    # the letterbox: the whole photo, scaled by 64/240 and centred vertically (60 px of pad)
    np.testing.assert_allclose(boxes[0][0], np.array([100, 100, 140, 140]) * 64 / 240)
    for view, b in zip(views, boxes, strict=True):
        for x0, y0, x1, y1 in b:
            patch = view[int(y0) + 1 : int(y1) - 1, int(x0) + 1 : int(x1) - 1]
            assert patch.size and patch.mean() > 150  # every kept box is on the object


def test_bad_photo_folders_are_named(tmp_path) -> None:
    with pytest.raises(PhotoError, match="not a folder"):
        read_yolo(tmp_path / "none", tmp_path)
    cv2.imwrite(str(tmp_path / "a.jpg"), np.zeros((8, 8, 3), np.uint8))
    (tmp_path / "labels").mkdir()
    (tmp_path / "labels" / "a.txt").write_text("0 0.5 nonsense\n")
    with pytest.raises(PhotoError, match=r"a\.txt"):
        read_yolo(tmp_path, tmp_path / "labels")
    table = tmp_path / "boxes.csv"
    table.write_text("filename,x\na.jpg,1\n")
    with pytest.raises(PhotoError, match=r"boxes\.csv"):
        read_csv_boxes(table, tmp_path)


def test_multi_object_ap_counts_each_true_box_once() -> None:
    truth = [np.array([[0, 0, 10, 10], [20, 20, 30, 30]], float), np.zeros((0, 4))]
    one = Detections(np.array([[0, 0, 10, 10], [0, 0, 10, 10]], float), np.array([0.9, 0.8]))
    assert multi_object_ap([one, Detections.empty()], truth) == pytest.approx(0.5)
    both = Detections(np.array([[0, 0, 10, 10], [20, 20, 30, 30]], float), np.array([0.9, 0.8]))
    assert multi_object_ap([both, Detections.empty()], truth) == pytest.approx(1.0)
    stray = Detections(np.array([[0, 0, 10, 10]], float), np.array([0.95]))
    assert multi_object_ap([both, stray], truth) < 1.0  # a claim on an empty photo


def test_the_packaged_trunk_loads_and_a_wrong_file_is_named(tmp_path) -> None:
    backbone = Backbone()
    load_trunk(backbone, TRUNK)
    assert backbone(torch.zeros(1, 3, 128, 128)).shape == (1, 64, 16, 16)
    wrong = tmp_path / "wrong.pth"
    torch.save({"conv1.0.weight": torch.zeros(3, 3, 3, 3)}, wrong)
    with pytest.raises(WeightsError, match=r"wrong\.pth.*shufflenet_v2_x0_5"):
        load_trunk(backbone, wrong)


def test_old_and_misshapen_weights_files_are_refused_by_name(tmp_path) -> None:
    old = tmp_path / "old.pt"
    torch.save({"format": "curiosity-centernet-1", "backbone": {}, "head": {}}, old)
    with pytest.raises(WeightsError, match=r"old\.pt.*older Curiosity.*curiosity pretrain"):
        CenterNetDetector(CenterNetConfig(weights=str(old)))
    misshapen = tmp_path / "misshapen.pt"
    small = torch.nn.Conv2d(3, 4, 3)
    save_centernet(small, small, misshapen, {})
    with pytest.raises(WeightsError, match=r"misshapen\.pt: backbone weights do not fit"):
        CenterNetDetector(CenterNetConfig(weights=str(misshapen)))


@needs_photos
def test_readers_give_boxes_on_the_objects() -> None:
    coco = read_yolo(
        DATA / "coco128" / "images" / "val2017",
        DATA / "coco128" / "object_detection" / "labels" / "val2017",
    )
    raccoons = read_csv_boxes(
        DATA / "raccoon" / "data" / "test_labels.csv", DATA / "raccoon" / "images"
    )
    assert len(coco) == 128 and sum(len(p.boxes) for p in coco) == 898
    assert len(raccoons) > 30 and all(len(p.boxes) >= 1 for p in raccoons)
    for photo in coco + raccoons:
        h, w = photo.image.shape[:2]
        assert (photo.boxes[:, 2:] > photo.boxes[:, :2]).all()
        assert (photo.boxes[:, 2] <= w).all() and (photo.boxes[:, 3] <= h).all()


@needs_photos
def test_the_base_model_finds_the_real_ring_subject() -> None:
    """P_0 on the real ring was 0.001 with the render-only base model; with the real-image
    trunk, one box then scales the detections to a subject that fills the frame."""
    from orbit.coco import read_space
    from orbit.space import square_resized
    from trainee.metrics import average_precision

    space = square_resized(read_space(RING))
    detector = CenterNetDetector()
    detector.reset(seed=0)
    detector.prepare(np.ascontiguousarray(space.views))
    p0 = average_precision(detector.detect(range(30)), space.boxes)
    assert p0 >= 0.10
    detector.training_round(0, space.boxes[0])
    top = detector.detect([15])[0].boxes[:1]
    assert iou_matrix(top, space.boxes[15:16])[0, 0] > 0.5  # the far side, sized by one box


@needs_photos
def test_bench_photos_reports_coco_ap_and_ring_p0() -> None:
    done = subprocess.run(
        curiosity_command("bench", "photos", "--coco", str(DATA / "coco128"), "--rings", str(RING)),
        capture_output=True,
        text=True,
        env=child_env(),
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    row = json.loads(done.stdout)["weights"]["builtin"]
    assert 0.0 < row["coco128_val"]["ap50_all"] <= row["coco128_val"]["ap50_8px"] <= 1.0
    assert row["coco128_val"]["objects"] == 898
    assert row["p0"]["dino_ring"] >= 0.10


def test_bench_photos_without_data_is_one_line(tmp_path) -> None:
    done = subprocess.run(
        curiosity_command("bench", "photos", "--coco", str(tmp_path / "absent")),
        capture_output=True,
        text=True,
        env=child_env(),
        timeout=120,
    )
    assert done.returncode == 2 and "absent" in done.stderr and "Traceback" not in done.stderr
    assert BUILTIN.is_file()


@pytest.mark.parametrize(
    ("flags", "named"),
    [(["--coco", "absent"], "absent"), (["--trunk", "missing.pth"], "missing.pth")],
)
def test_pretrain_names_a_bad_folder_or_trunk_before_any_work(tmp_path, flags, named) -> None:
    done = subprocess.run(
        curiosity_command("pretrain", *flags, "--out", str(tmp_path / "w.pt")),
        capture_output=True,
        text=True,
        env=child_env(),
        timeout=120,
        cwd=tmp_path,
    )
    assert done.returncode == 2 and named in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "w.pt").exists()
