"""The compiled free-space tests against their whole-array numpy form, on every scene."""

import numpy as np
import pytest

from envs.scenes import SCENE_NAMES, build_scene


def numpy_is_free(scene, flat: np.ndarray, margin: float) -> np.ndarray:
    inside = np.all((flat > scene.bounds_lo + margin) & (flat < scene.bounds_hi - margin), axis=1)
    lo, hi = scene._box_lo - margin, scene._box_hi + margin
    in_box = np.all((flat[:, None, :] > lo[None]) & (flat[:, None, :] < hi[None]), axis=2)
    return inside & ~in_box.any(axis=1)


def numpy_segment_free(scene, a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    if not numpy_is_free(scene, np.stack([a, b]), margin).all():
        return False
    d = b - a
    lo, hi = scene._box_lo - margin, scene._box_hi + margin
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0, t1 = (lo - a) * inv, (hi - a) * inv
    tmin, tmax = np.minimum(t0, t1), np.maximum(t0, t1)
    par, in_slab = d == 0.0, (a > lo) & (a < hi)
    tmin = np.where(par, np.where(in_slab, -np.inf, np.inf), tmin)
    tmax = np.where(par, np.where(in_slab, np.inf, -np.inf), tmax)
    return not bool(np.any(np.maximum(tmin.max(axis=1), 0.0) < np.minimum(tmax.min(axis=1), 1.0)))


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_compiled_free_space_gives_the_numpy_forms_answers(name, pb_client):
    scene = build_scene(name, pb_client, seed=4)
    rng = np.random.default_rng(11)
    pts = rng.uniform(scene.bounds_lo - 0.2, scene.bounds_hi + 0.2, (4000, 3))
    corners = np.concatenate([scene._box_lo, scene._box_hi])  # on a face: strictly-inside tests decide
    pts = np.concatenate([pts, corners, corners + [0.0, 0.0, 1e-9]])
    for margin in (0.0, 0.3):
        np.testing.assert_array_equal(scene.is_free(pts, margin), numpy_is_free(scene, pts, margin))
        assert scene.is_free(pts.reshape(2, -1, 3), margin).shape == (2, len(pts) // 2)
        free = pts[numpy_is_free(scene, pts, margin)]
        a, b = free[rng.integers(0, len(free), 300)], free[rng.integers(0, len(free), 300)]
        b[:100, 2] = a[:100, 2]  # legs that keep one or two coordinates: the parallel-slab case
        b[:50, 1] = a[:50, 1]
        answers = [scene.segment_free(p, q, margin) for p, q in zip(a, b)]
        assert answers == [numpy_segment_free(scene, p, q, margin) for p, q in zip(a, b)]
        assert any(answers) and (name == "empty_room" or not all(answers))  # furniture blocks some legs
