"""pybullet's textured models as subjects and props: bounds, placement, streams, renders."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from scenes.meshes import MESH_KINDS, MESHES, data_path
from scenes.render import _quiet_c_output, pb
from scenes.scene import render_orbit, render_space
from scenes.world import NATURAL, PROP_SIZE_M, SUBJECTS, SceneConfig, generate_scene


@pytest.mark.parametrize("kind", MESH_KINDS)
def test_the_bounds_table_matches_pybullets_own(kind: str) -> None:
    """world.py sizes and places models from the table without loading them: a wrong entry
    would float a model, sink it or misjudge its size."""
    model = MESHES[kind]
    client = pb.connect(pb.DIRECT)
    try:
        with _quiet_c_output():
            uid = pb.loadURDF(
                f"{data_path()}/{model.urdf}",
                baseOrientation=pb.getQuaternionFromEuler(model.euler),
                useFixedBase=True,
                physicsClientId=client,
            )
        corners = [
            pb.getAABB(uid, link, physicsClientId=client)
            for link in range(-1, pb.getNumJoints(uid, physicsClientId=client))
        ]
    finally:
        pb.disconnect(physicsClientId=client)
    low = np.min([c[0] for c in corners], axis=0)
    high = np.max([c[1] for c in corners], axis=0)
    np.testing.assert_allclose(high, model.high, atol=0.005)
    # The table's collision shape is its top alone; its legs reach the ground (z = 0).
    checked = 2 if kind == "table" else 3
    np.testing.assert_allclose(low[:checked], model.low[:checked], atol=0.005)


def test_props_come_from_their_own_stream() -> None:
    """Adding props leaves the rest of the scene, its varied look included, as it was."""
    for style in ("flat", "varied"):
        plain = generate_scene(SceneConfig(style=style), 4)
        propped = generate_scene(SceneConfig(style=style, props=(3, 6)), 4)
        n = len(plain.others)
        assert propped.others[:n] == plain.others and propped.look == plain.look
        props = propped.others[n:]
        assert 3 <= len(props) <= 6 and all(o.role == "prop" for o in props)
        assert propped.metadata()["props"] == [o.kind for o in props]
        assert generate_scene(SceneConfig(style=style, props=(3, 6)), 4) == propped


def test_props_are_models_in_the_annulus_at_their_drawn_size() -> None:
    config = SceneConfig(props=(4, 4))
    kinds = set()
    for seed in range(12):
        for o in generate_scene(config, seed).others[-4:]:
            kinds.add(o.kind)
            (part,) = o.parts
            assert part.shape == "mesh" and part.mesh == o.kind and part.colour == NATURAL
            size = part.size[0] * MESHES[o.kind].extent
            assert PROP_SIZE_M[0] - 1e-9 <= size <= PROP_SIZE_M[1] + 1e-9
            r = np.hypot(o.x, o.y)
            assert r - o.radius + 1e-9 >= 10.0 and r + o.radius <= 35.0 + 1e-9
    assert len(kinds) >= 6  # the draw reaches most of the models


def test_a_model_subject_keeps_its_colours_and_its_decoys_are_tinted() -> None:
    scene = generate_scene(SceneConfig(subject="duck", decoys=2), 0)
    assert scene.subject.parts[0].colour == NATURAL
    decoys = [o for o in scene.others if o.role == "decoy"]
    assert len(decoys) == 2 and all(d.kind == "duck" for d in decoys)
    assert all(d.parts[0].colour != NATURAL for d in decoys)
    # Drawing a subject still takes the paper's six only.
    assert {generate_scene(SceneConfig(), s).subject.kind for s in range(40)} == set(SUBJECTS)


@pytest.mark.parametrize("kind", MESH_KINDS)
def test_a_model_subject_renders_in_view_and_on_the_ground(kind: str) -> None:
    config = SceneConfig(subject=kind, n_obs=(0, 0), centre_jitter_m=0.0, image_size=96)
    orbit = render_orbit(config, 1)
    space = orbit.space
    assert space.has_subject.all(), kind  # nothing can hide it
    sides = np.maximum(space.boxes[:, 2] - space.boxes[:, 0], space.boxes[:, 3] - space.boxes[:, 1])
    # About 8 m at 60 m with a 37 degree lens is about 19 px of 96: not a speck, not the frame.
    assert 8 <= np.median(sides) <= 45, (kind, np.median(sides))
    # The camera aims at the image centre, 2.5 m above the ground under the subject: a model
    # standing on the ground reaches below it in every view (the table, lifted by the height of
    # its collision top, would float clear of it).
    assert np.all(space.boxes[:, 3] > 48), (kind, space.boxes[:, 3])


def test_a_prop_is_rendered_and_segmented_as_one_object() -> None:
    config = SceneConfig(n_obs=(0, 0), props=(3, 3))
    orbit = render_orbit(config, 2)
    seen = ~np.isnan(orbit.object_boxes[:, 1:, 0])  # (views, props)
    assert seen.any(axis=0).all()  # every prop shows in some view, under its own index


def test_a_varied_scene_renders_its_props_with_their_own_textures() -> None:
    """The varied look textures the objects it drew for and leaves the models' own."""
    plain = render_space(SceneConfig(style="varied", n_obs=(0, 0)), 6)
    propped = render_space(SceneConfig(style="varied", n_obs=(0, 0), props=(2, 2)), 6)
    assert not np.array_equal(plain.views, propped.views)  # the props show somewhere
    # The subject is the same object under the same look: its box is the same in every view
    # that no prop hides any of it.
    same = plain.visible_fraction == propped.visible_fraction
    assert same.sum() >= 15
    np.testing.assert_array_equal(plain.boxes[same], propped.boxes[same])


def test_scene_command_takes_a_model_subject_and_props(tmp_path) -> None:
    out = tmp_path / "scene"
    run = subprocess.run(
        [sys.executable, "-m", "curiosity_cli", "scene", "--seed", "2", "--subject", "r2d2",
         "--props", "2-3", "--out", str(out)],
        capture_output=True, text=True,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    info = json.loads((out / "annotations.json").read_text())["info"]
    assert info["subject"] == "r2d2" and 2 <= len(info["props"]) <= 3
    bad = subprocess.run(
        [sys.executable, "-m", "curiosity_cli", "scene", "--seed", "2", "--props", "30",
         "--out", str(tmp_path / "bad")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert bad.returncode == 2 and "props" in bad.stderr and "Traceback" not in bad.stderr


def test_props_out_of_range_are_named() -> None:
    with pytest.raises(ValueError, match="props"):
        SceneConfig(props=(3, 1))
    assert dataclasses.replace(SceneConfig(), props=(0, 20)).props == (0, 20)
