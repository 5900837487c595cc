"""The free space of two scans under an answer (training/free_space.py), the twin of
`core::clouds::free_space`."""

from __future__ import annotations

import json

import numpy as np

from training.free_space import RangeImage, Scene
from training.golden import FREE_SPACE_GOLDEN, corner_room, free_space_case


def wall(x: float) -> np.ndarray:
    """A 2 m square wall at `x` ahead of a sensor at the origin, 5 cm voxels."""
    g = np.arange(-20, 21) * 0.05
    return np.stack(np.meshgrid([x], g, g), -1).reshape(-1, 3)


def test_only_a_surface_moved_into_space_the_sensor_saw_through_contradicts_it():
    scene = Scene(wall(3.0), wall(3.0), 0.05)
    identity = np.eye(3)
    assert scene.contradicted(identity, np.zeros(3), 0.1) == 0.0
    assert scene.contradicted(identity, np.array([-0.5, 0.0, 0.0]), 0.1) > 0.9  # nearer
    assert scene.contradicted(identity, np.array([-0.08, 0.0, 0.0]), 0.1) == 0.0  # within the margin
    assert scene.contradicted(identity, np.array([0.0, 0.3, 0.0]), 0.1) == 0.0  # along the wall
    assert scene.contradicted(identity, np.array([0.0, 10.0, 0.0]), 0.1) == 0.0  # out of view
    # Behind the target's wall; but then the target's lies in front of the source's.
    assert scene.contradicted(identity, np.array([0.5, 0.0, 0.0]), 0.1) > 0.9


def test_azimuth_wraps_round_and_a_neighbouring_bins_nearer_surface_counts():
    def at(azimuth_deg, r):
        a, e = np.radians(azimuth_deg), np.radians(0.25)
        return r * np.array([[np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)]])

    # Two surfaces more, to either side: the image looked round the horizon, its pole is z.
    image = RangeImage(
        np.concatenate([at(-0.25, 2.0), at(0.25, 4.0), at(90.0, 4.0), at(-90.0, 2.0)]), np.zeros(3), 0.0
    )
    assert image.pole == 2
    assert image.contradicted(at(0.25, 3.0), 0.1) == 0.0
    assert image.contradicted(at(0.25, 1.5), 0.1) == 1.0
    assert image.contradicted(at(180.0, 1.0), 0.1) == 0.0


def test_each_image_turns_about_the_axis_its_directions_spread_least_along():
    # As core::clouds::free_space's test of the name: a depth camera's wall along +z, wider
    # than tall, is binned about y, and behaves there as the sideways wall does about z.
    g = np.arange(-20, 21) * 0.05
    camera_wall = np.stack(np.meshgrid(g, g[8:-8], [3.0]), -1).reshape(-1, 3)
    assert RangeImage(camera_wall, np.zeros(3), 0.05).pole == 1
    a = np.radians(np.arange(360.0))
    band = (10.0 + np.arange(360) % 7)[:, None] * np.stack([np.cos(a), np.sin(a), np.full(360, 0.004)], 1)
    assert RangeImage(band, np.zeros(3), 0.3).pole == 2
    scene, identity = Scene(camera_wall, camera_wall, 0.05), np.eye(3)
    assert scene.contradicted(identity, np.zeros(3), 0.1) == 0.0
    assert scene.contradicted(identity, np.array([0.0, 0.0, -0.5]), 0.1) > 0.9


def square(x: float, side: float, voxel: float, shift: float) -> np.ndarray:
    """A square of `side` metres at `x` ahead, on a grid of `voxel` offset by `shift` in y and z."""
    n = round(side / voxel)
    g = shift + voxel * (np.arange(n + 1) - n // 2)
    return np.stack(np.meshgrid([x], g, g), -1).reshape(-1, 3)


def test_a_near_surface_of_coarse_voxels_hides_what_lies_behind_it_between_their_centres():
    # As core::clouds::free_space's test of the name: 30 cm voxels of a wall 5 m ahead of a far
    # wall at 30 m, the other scan's voxels of the near wall half a voxel along.
    voxel, identity = 0.3, np.eye(3)
    target = np.concatenate([square(5.0, 3.0, voxel, 0.0), square(30.0, 24.0, voxel, 0.0)])
    source = square(5.0, 3.0, voxel, 0.5 * voxel)
    assert Scene(source, target, voxel).contradicted(identity, np.zeros(3), 2 * voxel) == 0.0
    assert Scene(source, target, 0.0).contradicted(identity, np.zeros(3), 2 * voxel) > 0.5


def test_the_committed_free_space_golden_file_is_what_this_twin_answers():
    # The Rust side is core::clouds::free_space::tests::free_space_matches_its_python_twin.
    committed = json.loads(FREE_SPACE_GOLDEN.read_text())
    fresh = free_space_case()
    assert np.allclose(committed["source"], fresh["source"]) and len(committed["source"]) < len(corner_room())
    for old, new in zip(committed["cases"], fresh["cases"], strict=True):
        assert old["motion"] == new["motion"] and old["free_space"] == new["free_space"]
    shares = {c["motion"]: c["free_space"] for c in fresh["cases"]}
    assert shares["true"] == 0.0 and min(shares["turned"], shares["nearer"]) > 0.05
