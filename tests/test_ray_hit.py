"""The first-ray-hit search without a spatial index gives what trimesh's ray query gives: the same
rays hit, on the same faces, at the same points, on the default phantom's wall (seeded random
rays from inside the airway and from outside it), and a ray into empty space hits nothing."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from planner.world.geometry.ray_hit import RayCaster, first_ray_hit, first_ray_hits
from planner.world.phantom import DEFAULT_PHANTOM, load_phantom


@pytest.fixture(scope="module")
def wall():
    return load_phantom(DEFAULT_PHANTOM).wall_mesh


def _random_rays(mesh, n: int, seed: int):
    """Half from 0.5 mm inside the wall at random faces, half from anywhere in its box (often outside)."""
    rng = np.random.default_rng(seed)
    lo, hi = mesh.bounds
    centre = mesh.triangles_center[rng.integers(0, len(mesh.faces), n // 2)]
    inward = -mesh.face_normals[rng.integers(0, len(mesh.faces), n // 2)]
    origins = np.vstack([centre + 0.5 * inward, rng.uniform(lo, hi, (n - n // 2, 3))])
    directions = rng.normal(size=(n, 3))
    return origins, directions / np.linalg.norm(directions, axis=1, keepdims=True)


@pytest.mark.parametrize("seed", [7, 8, 9])
def test_first_hits_are_trimesh_s_on_the_default_phantom(wall, seed):
    origins, directions = _random_rays(wall, 60, seed=seed)
    want_loc, want_ray, want_face = wall.ray.intersects_location(origins, directions, multiple_hits=False)
    got_loc, got_ray, got_face = first_ray_hits(wall, origins, directions)
    order = np.argsort(want_ray)
    assert len(want_ray) > 20  # the oracle has something to say
    assert np.array_equal(got_ray, want_ray[order])
    assert np.array_equal(got_face, want_face[order])
    assert np.allclose(got_loc, want_loc[order], atol=1e-9)


def test_one_ray_gives_the_point_on_the_face_it_names(wall):
    centre, inward = wall.triangles_center[123], -wall.face_normals[123]
    hit = first_ray_hit(wall, centre + 0.5 * inward, -inward)  # back to the face it started from
    assert hit is not None
    point, face = hit
    assert np.allclose(point, centre, atol=1e-6) and face == 123


def test_a_ray_into_empty_space_hits_nothing(wall):
    lo, hi = wall.bounds
    far = hi + 100.0
    assert first_ray_hit(wall, far, np.array([1.0, 0.0, 0.0])) is None
    points, rays, faces = first_ray_hits(wall, far[None], np.array([[1.0, 0.0, 0.0]]))
    assert points.shape == (0, 3) and rays.shape == (0,) and faces.shape == (0,)


def test_one_caster_serves_many_batches_as_trimesh_does(wall):
    caster = RayCaster(wall)
    for seed in (11, 12):
        origins, directions = _random_rays(wall, 20, seed=seed)
        want_loc, want_ray, want_face = wall.ray.intersects_location(origins, directions, multiple_hits=False)
        got_loc, got_ray, got_face = caster.first_hits(origins, directions)
        order = np.argsort(want_ray)
        assert np.array_equal(got_ray, want_ray[order]) and np.array_equal(got_face, want_face[order])
        assert np.allclose(got_loc, want_loc[order], atol=1e-9)


def test_one_triangle_and_no_triangle():
    """A ray along -z through (0.2, 0.3) meets the triangle z = 5 there; behind it, or beside it, no hit."""
    tri = trimesh.Trimesh([[0, 0, 5], [1, 0, 5], [0, 1, 5]], [[0, 1, 2]], process=False)
    point, face = first_ray_hit(tri, [0.2, 0.3, 20.0], [0.0, 0.0, -1.0])
    assert np.allclose(point, [0.2, 0.3, 5.0]) and face == 0
    assert first_ray_hit(tri, [0.2, 0.3, 20.0], [0.0, 0.0, 1.0]) is None
    assert first_ray_hit(tri, [0.8, 0.8, 20.0], [0.0, 0.0, -1.0]) is None
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), process=False)
    assert first_ray_hit(empty, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]) is None
