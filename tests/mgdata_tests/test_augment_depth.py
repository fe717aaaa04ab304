"""A sample's depth under the 22 variants: the mask's own nearest-neighbour warp, the same degrees check."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from markers import marker_sample
from mgdata.augment import augment, augment_depth
from mgdata.errors import DataError

H, W = 72, 88


@pytest.mark.parametrize("variant", [(False, 0), (True, 0), (False, 5), (True, -3), (False, 37.5)])
def test_depth_turns_pixel_for_pixel_as_the_mask(variant):
    """A depth that is the mask (0 off it: no reading) turns into the turned mask: one warp, holes stay 0."""
    mask = np.zeros((H, W), bool)
    mask[20:60, 30:50] = True
    mask[25:30, 35:40] = False
    s = dataclasses.replace(marker_sample(H, W, W / 2, H / 2, 0.3), mask=mask)
    depth = np.where(mask, np.float32(0.7), np.float32(0))
    moved = augment_depth(depth, *variant)
    assert moved.dtype == np.float32 and set(np.unique(moved)) <= {0.0, np.float32(0.7)}
    np.testing.assert_array_equal(moved > 0, augment(s, *variant).mask)


@pytest.mark.parametrize("degrees", [400.0, -180.5, float("nan"), float("inf")])
def test_depth_refuses_the_degrees_the_image_refuses(degrees):
    s = marker_sample(H, W, W / 2, H / 2, 0.3)
    depth = np.full((H, W), 0.7, np.float32)
    for turn in (lambda: augment(s, False, degrees), lambda: augment_depth(depth, True, degrees)):
        with pytest.raises(DataError, match="outside"):
            turn()
