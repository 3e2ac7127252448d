"""The census matching cost (cot_stereo_ros.census)."""
from __future__ import annotations

import numpy as np
import pytest

from cot_stereo_ros.census import census_cost, census_transform


def test_census_sets_one_bit_per_darker_neighbour():
    g = np.full((5, 5), 100, np.uint8)
    g[2, 2] = 200  # brighter than its 8 neighbours
    assert census_transform(g, 1)[2, 2] == 0xFF
    g[2, 2] = 50  # darker than all of them
    assert census_transform(g, 1)[2, 2] == 0
    assert census_transform(np.zeros((4, 4), np.uint8), 3).max() == 0


def test_census_ignores_gain_and_gamma_differences():
    """Only the order of intensities counts: a strictly increasing remapping changes nothing."""
    g = np.random.default_rng(0).integers(0, 128, (30, 40), np.uint8)
    remapped = np.round(255 * ((2 * g.astype(np.float64) + 1) / 256) ** 0.6).astype(np.uint8)
    assert len(np.unique(remapped)) == len(np.unique(g))  # strictly increasing on these values
    np.testing.assert_array_equal(census_transform(g), census_transform(remapped))


def test_cost_is_zero_at_the_true_disparity_and_higher_elsewhere():
    rng = np.random.default_rng(1)
    scene = rng.integers(0, 255, (40, 100), np.uint8)
    d = 7
    left, right = scene[:, :-d], scene[:, d:]  # right(x) = left(x + d): left pixel x matches right pixel x - d
    cl, cr = census_transform(left), census_transform(right)
    true = census_cost(cl, cr, np.full(left.shape, d, np.float32), window=5)
    wrong = census_cost(cl, cr, np.full(left.shape, d + 3, np.float32), window=5)
    inner = (slice(5, -5), slice(d + 8, -5))
    assert true[inner].max() == 0
    assert wrong[inner].min() > 10  # about half of the 48 bits differ for unrelated patches


def test_non_finite_disparities_cost_the_most_and_do_not_raise():
    g = np.random.default_rng(2).integers(0, 255, (20, 30), np.uint8)
    c = census_transform(g)
    d = np.full(g.shape, 2.0, np.float32)
    d[5, 5], d[6, 6], d[7, 7] = np.nan, np.inf, -np.inf
    cost = census_cost(c, c, d, window=1)
    assert (cost[[5, 6, 7], [5, 6, 7]] == 64).all() and np.isfinite(cost).all() and cost.max() == 64


def test_bad_census_arguments():
    with pytest.raises(ValueError, match="census radius"):
        census_transform(np.zeros((8, 8), np.uint8), 4)
    with pytest.raises(ValueError, match="one grey"):
        census_transform(np.zeros((8, 8, 3), np.uint8))
