"""Procedural scenes rendered for real: determinism, occlusion, aim, decoys."""

import numpy as np
import pytest

from scenes.scene import render_orbit, render_space
from scenes.world import OBSTACLES, SUBJECTS, SceneConfig, generate_scene


def test_same_seed_gives_byte_identical_views() -> None:
    config = SceneConfig()
    a, b = render_space(config, 11), render_space(config, 11)
    assert a.views.tobytes() == b.views.tobytes()
    assert np.array_equal(a.boxes, b.boxes, equal_nan=True)
    assert a.metadata == b.metadata
    assert render_space(config, 12).views.tobytes() != a.views.tobytes()


def test_scene_follows_the_paper_distribution() -> None:
    config = SceneConfig(n_obs=(10, 15))
    kinds = set()
    for seed in range(40):
        scene = generate_scene(config, seed)
        kinds.add(scene.subject.kind)
        obstacles = [o for o in scene.others if o.role == "obstacle"]
        assert 10 <= len(obstacles) <= 15
        assert all(o.kind in OBSTACLES for o in obstacles)
        for o in obstacles:
            r = np.hypot(o.x, o.y)
            assert r - o.radius + 1e-9 >= 10.0 and r + o.radius <= 35.0 + 1e-9
        assert np.hypot(*scene.centre[:2]) <= 5.0 + 1e-9
    assert kinds == set(SUBJECTS)


def test_views_are_square_at_both_resolutions_and_aimed_at_the_subject() -> None:
    config = SceneConfig(n_obs=(0, 0), centre_jitter_m=0.0, image_size=96)
    for subject in SUBJECTS:
        space = render_space(SceneConfig(**{**config.__dict__, "subject": subject}), 1)
        assert space.views.shape == (30, 96, 96, 3)
        assert space.agent_views.shape == (30, 84, 84, 3)
        assert space.has_subject.all(), subject  # nothing can hide it
        centres = (space.boxes[:, :2] + space.boxes[:, 2:]) / 2
        # The camera aims 2.5 m above the subject's footprint centre: within a few pixels.
        assert np.abs(centres - 48).max() < 12, (subject, centres)


@pytest.mark.slow
def test_obstacles_hide_the_subject_in_some_views() -> None:
    config = SceneConfig(n_obs=(15, 20))
    partly = hidden = 0
    for seed in range(8):
        space = render_space(config, seed)
        vis = space.visible_fraction
        partly += int(((vis > 0.05) & (vis < 0.95)).sum())
        hidden += int((~space.has_subject).sum())
        # A view without a box is one where the subject is (nearly) hidden, and vice versa.
        assert np.all(vis[~space.has_subject] < config.hidden_threshold + 1e-9) or np.any(
            (space.boxes[:, 2] - space.boxes[:, 0]) < config.min_box_px
        )
        assert np.all(vis[space.has_subject] >= config.hidden_threshold)
    assert partly > 10 and hidden > 3


def test_empty_scene_shows_the_whole_subject() -> None:
    space = render_space(SceneConfig(n_obs=(0, 0)), 5)
    assert np.all(space.visible_fraction > 0.99)


def test_decoys_are_the_subject_kind_in_other_colours_and_leave_the_rest_alone() -> None:
    plain = generate_scene(SceneConfig(), 7)
    baited = generate_scene(SceneConfig(decoys=3), 7)
    assert baited.others[: len(plain.others)] == plain.others
    decoys = [o for o in baited.others if o.role == "decoy"]
    assert len(decoys) == 3
    for d in decoys:
        assert d.kind == baited.subject.kind
        diff = np.abs(np.subtract(d.parts[0].colour, baited.subject.parts[0].colour)).sum()
        assert diff >= 0.6
    rendered = render_orbit(SceneConfig(decoys=3), 7)
    seen = ~np.isnan(rendered.object_boxes[:, -3:, 0])
    assert seen.any(axis=0).all()  # every decoy appears in some view


def test_bad_scene_config_is_rejected() -> None:
    with pytest.raises(ValueError, match="subject"):
        SceneConfig(subject="dragon")
    with pytest.raises(ValueError, match="n_obs"):
        SceneConfig(n_obs=(5, 2))
    with pytest.raises(ValueError, match="annulus"):
        SceneConfig(annulus_m=(10.0, 80.0))
