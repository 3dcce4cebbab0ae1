"""The varied style: textures, light, camera and noise drawn per scene, the flat style kept."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest

from scenes.scene import render_space
from scenes.style import Look, develop, draw_look, texture_pixels
from scenes.world import SceneConfig, generate_scene
from tests.support.processes import SHARED

COCO = SHARED / "data" / "coco128"
SEEDS = range(8)


def test_the_varied_style_keeps_the_flat_scene_and_adds_a_look() -> None:
    for seed in SEEDS:
        flat = generate_scene(SceneConfig(), seed)
        varied = generate_scene(SceneConfig(style="varied"), seed)
        assert flat.look is None and isinstance(varied.look, Look)
        assert dataclasses.replace(varied, look=None) == flat
        assert len(varied.look.objects) == len(flat.objects)


def test_the_same_seed_renders_the_same_varied_views() -> None:
    config = SceneConfig(style="varied")
    one, two = render_space(config, 3), render_space(config, 3)
    assert np.array_equal(one.views, two.views)
    assert np.array_equal(one.boxes, two.boxes, equal_nan=True)
    assert not np.array_equal(one.views, render_space(config, 4).views)


def test_varied_scenes_span_more_subject_sizes_and_more_texture() -> None:
    heights: dict[str, list[float]] = {"flat": [], "varied": []}
    detail: dict[str, list[float]] = {"flat": [], "varied": []}
    for style in heights:
        for seed in SEEDS:
            space = render_space(SceneConfig(style=style), seed)
            seen = ~np.isnan(space.boxes[:, 0])
            heights[style].append(float(np.median(space.boxes[seen, 3] - space.boxes[seen, 1])))
            # Detail: mean absolute difference between horizontal neighbours.
            detail[style].append(float(np.abs(np.diff(space.views.astype(float), axis=2)).mean()))
    spread = {k: max(v) / min(v) for k, v in heights.items()}
    assert spread["varied"] > 1.5 * spread["flat"], heights  # seeds 0-7: 9.1 against 4.0
    assert np.mean(detail["varied"]) > 1.2 * np.mean(detail["flat"]), detail  # 3.97 against 2.85


def test_haze_grows_with_depth_and_noise_follows_the_frame() -> None:
    look = dataclasses.replace(
        draw_look(0, np.random.default_rng(0), 1),
        haze=0.5,
        blur_px=1,
        noise=0.0,
        jpeg_quality=95,
        sky=(1.0, 1.0, 1.0),
    )
    image = np.zeros((32, 32, 3), dtype=np.uint8)
    depth = np.tile(np.linspace(10.0, 400.0, 32), (32, 1))
    out = develop(image, np.zeros((32, 32), bool), depth, look, frame=0).astype(float)
    assert out[:, -4:].mean() > out[:, :4].mean() + 100
    noisy = dataclasses.replace(look, noise=5.0)
    a, b, c = (develop(image, np.zeros((32, 32), bool), depth, noisy, f) for f in (0, 0, 1))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_every_procedural_texture_kind_has_two_colours_of_detail() -> None:
    look = draw_look(5, np.random.default_rng(5), 40)
    for texture in (look.ground, *(t for t in look.objects if t is not None)):
        pixels = texture_pixels(texture)
        assert pixels.shape == (texture.size, texture.size, 3) and pixels.std() > 1.0


@pytest.mark.skipif(not COCO.is_dir(), reason=f"{COCO} absent (the shared photographs)")
def test_textures_from_a_photo_directory() -> None:
    config = SceneConfig(style="varied", texture_dir=str(COCO))
    look = generate_scene(config, 1).look
    assert look is not None
    photos = [t for t in (look.ground, *look.objects) if t is not None and t.kind == "photo"]
    assert photos and all(str(COCO) in t.photo for t in photos)
    assert render_space(config, 1).views.shape == (30, 128, 128, 3)


def test_bad_style_and_texture_dir_are_named(tmp_path) -> None:
    with pytest.raises(ValueError, match="style"):
        SceneConfig(style="glossy")
    with pytest.raises(ValueError, match="texture_dir"):
        SceneConfig(style="varied", texture_dir=str(tmp_path))  # holds no photographs
    run = subprocess.run(
        [sys.executable, "-m", "curiosity_cli", "scene", "--seed", "1", "--style", "varied",
         "--texture-dir", str(tmp_path / "missing"), "--out", str(tmp_path / "out")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert run.returncode == 2 and "texture_dir" in run.stderr
    assert "Traceback" not in run.stderr and not (tmp_path / "out").exists()


def test_a_flat_render_after_a_varied_one_is_the_same_as_before_it() -> None:
    """The renderer is shared per process: a varied look's light must not stay behind."""
    before = render_space(SceneConfig(), 0).views
    render_space(SceneConfig(style="varied"), 3)
    assert np.array_equal(render_space(SceneConfig(), 0).views, before)


def test_a_mixed_world_is_the_flat_or_the_varied_scene_of_each_seed() -> None:
    """``style mixed``: each scene is exactly one of the two, both occur, and a seed always
    picks the same one."""
    picked = []
    for seed in range(12):
        mixed = generate_scene(SceneConfig(style="mixed"), seed)
        flat, varied = (generate_scene(SceneConfig(style=s), seed) for s in ("flat", "varied"))
        assert mixed in (flat, varied) and generate_scene(SceneConfig(style="mixed"), seed) == mixed
        picked.append(mixed == varied)
    assert 0 < sum(picked) < len(picked)
    with pytest.raises(ValueError, match="texture_dir"):
        SceneConfig(style="flat", texture_dir=str(COCO))


def test_a_killed_renderer_leaves_no_textures_on_disk(tmp_path) -> None:
    """Ray actors and pool workers end without ``atexit``: textures must not outlive loading
    (they once filled the disk, a directory of hundreds of MB per killed process)."""
    code = (
        "import os\n"
        "from scenes.scene import render_space\n"
        "from scenes.world import SceneConfig\n"
        "space = render_space(SceneConfig(style='varied'), 3)\n"
        "assert space.views.std() > 1.0\n"
        "os._exit(0)\n"
    )
    run = subprocess.run(
        [sys.executable, "-c", code],
        env={**os.environ, "TMPDIR": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    assert list(tmp_path.iterdir()) == []
