"""What each network input (``ModelConfig.input``, :data:`mgmodel.choices.INPUTS`) is made of, channel by
channel: the one table that the network's normalisation (:mod:`mgmodel.nets`), the loader's padding
(:func:`mgmodel.depth.fill_values`) and inference's rotations (:mod:`mgmodel.infer`) all read.

The colour channels are RGB in [0, 1], normalised by ImageNet's mean and std as the official release
does; the height channel, after them, is height above the table in metres
(:func:`mgmodel.depth.height_image`), divided by :data:`HEIGHT_SCALE_M`. Area from outside the image
(padding, a rotation's corners) is the table: its grey, height 0. No torch here.
"""

from __future__ import annotations

from dataclasses import dataclass

from mgdata.episode.labels import TABLE_GREY

__all__ = ["HEIGHT_SCALE_M", "IMAGENET_MEAN", "IMAGENET_STD", "INPUT_LAYOUTS", "InputLayout"]

#: The network divides heights by this (metres): household objects stand 2–20 cm tall.
HEIGHT_SCALE_M = 0.05
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class InputLayout:
    """One input: the three colour channels and/or, after them, the height channel."""

    colour: bool
    height: bool

    @property
    def channels(self) -> int:
        return 3 * self.colour + self.height

    def fill(self, grey: tuple[int, int, int] | None = TABLE_GREY) -> tuple[float, ...]:
        """Per channel, the value of area from outside the image: the table's ``grey`` (0–255 RGB;
        None: black) on colour, height 0."""
        colour = (0.0, 0.0, 0.0) if grey is None else tuple(c / 255 for c in grey)
        return self._channels(colour, 0.0)

    @property
    def mean(self) -> tuple[float, ...]:
        return self._channels(IMAGENET_MEAN, 0.0)

    @property
    def std(self) -> tuple[float, ...]:
        return self._channels(IMAGENET_STD, HEIGHT_SCALE_M)

    def _channels(self, colour: tuple[float, ...], height: float) -> tuple[float, ...]:
        return (*(colour if self.colour else ()), *((height,) if self.height else ()))


#: The layout of each input, by its ``ModelConfig.input`` name.
INPUT_LAYOUTS: dict[str, InputLayout] = {
    "rgb": InputLayout(colour=True, height=False),
    "rgbd": InputLayout(colour=True, height=True),
    "depth": InputLayout(colour=False, height=True),
}
