"""One table of what each network input is made of: the network and the loader's padding follow it."""

from __future__ import annotations

import pytest
import torch

from mgmodel.choices import INPUTS
from mgmodel.depth import fill_values
from mgmodel.inputs import HEIGHT_SCALE_M, INPUT_LAYOUTS
from mgmodel.nets import ModelConfig


def test_every_input_has_a_layout():
    assert tuple(INPUT_LAYOUTS) == INPUTS


@pytest.mark.parametrize("input", INPUTS)
def test_network_and_padding_follow_the_layout(input):
    layout = INPUT_LAYOUTS[input]
    net = ModelConfig.from_preset("small", input=input).build()
    assert net.config.channels == layout.channels == len(layout.fill()) == net.mean.shape[1] == net.std.shape[1]
    assert (net.std[0, -1].item() == pytest.approx(HEIGHT_SCALE_M)) == layout.height
    assert fill_values(input) == layout.fill()
    with torch.no_grad():
        assert net.eval()(torch.rand(2, layout.channels, 40, 40)).shape == (2, 3, 40, 40)
