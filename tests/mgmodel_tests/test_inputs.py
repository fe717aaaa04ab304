"""One table of what each network input is made of: the network, the loader's padding and the
16 rotations of inference all follow it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mgmodel.choices import INPUTS
from mgmodel.depth import fill_values
from mgmodel.infer import rotated_batch
from mgmodel.inputs import HEIGHT_SCALE_M, INPUT_LAYOUTS
from mgmodel.nets import ModelConfig


def test_every_input_has_a_layout():
    assert tuple(INPUT_LAYOUTS) == INPUTS


@pytest.mark.parametrize("input", INPUTS)
def test_network_padding_and_rotations_follow_the_layout(input):
    layout = INPUT_LAYOUTS[input]
    net = ModelConfig.from_preset("small", input=input).build()
    assert net.config.channels == layout.channels == len(layout.fill()) == net.mean.shape[1] == net.std.shape[1]
    assert (net.std[0, -1].item() == pytest.approx(HEIGHT_SCALE_M)) == layout.height
    assert fill_values(input) == layout.fill()
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (40, 40, 3), dtype=np.uint8)
    depth = rng.uniform(0.70, 0.75, (40, 40)).astype(np.float32)
    for grey in ((128, 128, 128), (10, 200, 30), None):
        x = rotated_batch(image, 16, fill=grey, depth=depth, input=input)
        assert x.shape == (16, layout.channels, 40, 40)
        corner = x[2, :, 0, 0]  # orientation 2 (45°) brings the corner in from outside the image
        torch.testing.assert_close(corner, torch.tensor(layout.fill(grey)), atol=1e-6, rtol=0)
