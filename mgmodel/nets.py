"""The affordance interpreter network (paper §III-C) and the MAG baseline (Zeng et al. 2018).

Both map a batch of RGB images, float in [0, 1], shape (B, 3, H, W), to per-pixel logits of
shape (B, 3, H, W) over the channels 0 graspable, 1 ungraspable, 2 background, for a
*horizontal* grasp (closing direction along +x). The ImageNet mean/std normalisation happens
inside the module, so every caller (training, inference, benchmarks) feeds the same thing:
``uint8 / 255``. With ``ModelConfig.input`` "rgbd" a fourth channel follows the colour, "depth"
is that channel alone: height above the table in metres (:func:`mgmodel.depth.height_image`),
divided by :data:`mgmodel.inputs.HEIGHT_SCALE_M` inside the module (each input's channels and their
normalisation: :data:`mgmodel.inputs.INPUT_LAYOUTS`). Only the first layer differs.

Layout (official release, docs/DESIGN.md §6):

- Encoder: a ResNet built here (no torchvision, no pretrained weights; nothing can be downloaded)
  to output stride 16, the last stage dilated instead of strided, as TF-slim's atrous ResNet.
- :class:`AffordanceNet` head: [3×3 conv + ReLU + ×2 bilinear] four times back to full resolution,
  then a 5×5 conv to 3 classes; no batch norm in the head.
- :class:`MAGNet` head: 1×1 convs (512, 128, 3) on the stride-16 features, ×2 bilinear to 1/8
  resolution (the official MAG's 36×36 at 288²), then ×8 bilinear to full resolution, which is
  how the paper compares it (Fig. 6a/b). Same encoder as AffordanceNet, so the comparison
  isolates the head and the loss.

Inputs whose sides are not multiples of 16 work: the last upsampling goes to the exact input size.
Weights and activations are kept channels-last (NHWC): on the CPU this trains the small preset
1.5–2× faster (oneDNN), and it is the layout cuDNN prefers under mixed precision.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from mgdata.errors import DataError

from mgmodel.choices import ARCHS, INPUTS, PRESETS
from mgmodel.inputs import INPUT_LAYOUTS

N_CLASSES = 3


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a network, written into checkpoints as a plain dict.

    The numbers of a preset are stored, not just its name, so a checkpoint still loads after a
    preset is retuned. ``class_scale`` multiplies the data pipeline's per-pixel weight by the
    pixel's target class: ``mag`` trains with no background loss (paper Fig. 6a), ``mag-bg`` with
    it (Fig. 6b). ``input_noise`` is the official release's N(1, σ) multiplicative noise on the
    normalised input (σ = 0.01 there); we apply it in training mode only. ``input`` is what the
    network sees (:data:`mgmodel.inputs.INPUT_LAYOUTS`); a checkpoint written before it existed reads as "rgb".
    """

    arch: str = "metagrasp"
    preset: str = "small"
    block: str = "basic"
    layers: tuple[int, ...] = (1, 1, 1, 1)
    widths: tuple[int, ...] = (16, 32, 64, 128)
    stem_width: int = 16
    stem_kernel: int = 3
    stem_pool: bool = False
    head_widths: tuple[int, ...] = (64, 32, 16, 16)
    mag_widths: tuple[int, ...] = (64, 32)
    input_size: int = 224
    input_noise: float = 0.0
    class_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    input: str = "rgb"

    def __post_init__(self):
        if self.input not in INPUTS:
            raise DataError(f"ModelConfig.input: {self.input!r} is not one of {', '.join(INPUTS)}")
        if self.arch not in ARCHS:
            raise DataError(f"ModelConfig.arch: {self.arch!r} is not one of {', '.join(ARCHS)}")
        if self.block not in ("basic", "bottleneck"):
            raise DataError(f"ModelConfig.block: {self.block!r} is not 'basic' or 'bottleneck'")
        if len(self.layers) != 4 or len(self.widths) != 4 or min(self.layers) < 1:
            raise DataError("ModelConfig: layers and widths need 4 stages, each of at least one block")
        if len(self.head_widths) != 4 or len(self.mag_widths) != 2 or len(self.class_scale) != N_CLASSES:
            raise DataError("ModelConfig: head_widths needs 4 entries, mag_widths 2, class_scale 3")
        for name in ("layers", "widths", "head_widths", "mag_widths", "class_scale"):
            object.__setattr__(self, name, tuple(getattr(self, name)))

    @classmethod
    def from_preset(cls, preset: str = "small", arch: str = "metagrasp", **overrides) -> "ModelConfig":
        if preset not in PRESETS:
            raise DataError(f"preset: {preset!r} is not one of {', '.join(PRESETS)}")
        if arch not in ARCHS:
            raise DataError(f"arch: {arch!r} is not one of {', '.join(ARCHS)}")
        values = dict(_PRESETS[preset], arch=arch, preset=preset)
        values["class_scale"] = (1.0, 1.0, 0.0) if arch == "mag" else (1.0, 1.0, 1.0)
        values.update(overrides)
        return cls(**values)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise DataError(f"ModelConfig: unknown keys {sorted(unknown)}")
        return cls(**d)

    @property
    def channels(self) -> int:
        return INPUT_LAYOUTS[self.input].channels

    def build(self) -> nn.Module:
        return AffordanceNet(self) if self.arch == "metagrasp" else MAGNet(self)


_PRESETS = {
    # ResNet-50 v1: 7×7/2 stem + max-pool, bottlenecks (3, 4, 6, 3) with outputs 256..2048,
    # 288² input (the 200² workspace padded by 44 px).
    "full": dict(block="bottleneck", layers=(3, 4, 6, 3), widths=(64, 128, 256, 512), stem_width=64,
                 stem_kernel=7, stem_pool=True, head_widths=(512, 256, 128, 64), mag_widths=(512, 128),
                 input_size=288),
    # CPU-trainable: one basic block per stage, 16..128 channels, 3×3/2 stem and no pool (the
    # first stage strides instead), 224² input.
    "small": dict(block="basic", layers=(1, 1, 1, 1), widths=(16, 32, 64, 128), stem_width=16,
                  stem_kernel=3, stem_pool=False, head_widths=(64, 32, 16, 16), mag_widths=(64, 32),
                  input_size=224),
}


def build_model(arch: str = "metagrasp", preset: str = "small", **overrides) -> nn.Module:
    """``build_model("mag-bg", "full")``; keyword overrides go to :class:`ModelConfig`."""
    return ModelConfig.from_preset(preset, arch, **overrides).build()


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, width: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        cout = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 3, stride, dilation, dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, cout, 3, 1, dilation, dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.last_bn = self.bn2
        self.shortcut = _shortcut(cin, cout, stride)

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.shortcut(x), inplace=True)


class Bottleneck(nn.Module):
    """ResNet v1 bottleneck, stride on the 3×3 conv (as torchvision's v1.5)."""

    expansion = 4

    def __init__(self, cin: int, width: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        cout = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, dilation, dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, cout, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(cout)
        self.last_bn = self.bn3
        self.shortcut = _shortcut(cin, cout, stride)

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = F.relu(self.bn2(self.conv2(y)), inplace=True)
        y = self.bn3(self.conv3(y))
        return F.relu(y + self.shortcut(x), inplace=True)


def _shortcut(cin: int, cout: int, stride: int) -> nn.Module:
    if stride == 1 and cin == cout:
        return nn.Identity()
    return nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))


class Encoder(nn.Module):
    """ResNet trunk at output stride 16: stages at strides 4, 8, 16 and a dilated 16."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        block = Bottleneck if cfg.block == "bottleneck" else BasicBlock
        k = cfg.stem_kernel
        self.stem = nn.Sequential(nn.Conv2d(cfg.channels, cfg.stem_width, k, 2, k // 2, bias=False),
                                  nn.BatchNorm2d(cfg.stem_width), nn.ReLU(inplace=True))
        self.pool = nn.MaxPool2d(3, 2, 1) if cfg.stem_pool else nn.Identity()
        # With the pool the stem already reaches stride 4; without it the first stage strides.
        strides = (1 if cfg.stem_pool else 2, 2, 2, 1)
        dilations = (1, 1, 1, 2)
        stages, cin = [], cfg.stem_width
        for n, width, stride, dilation in zip(cfg.layers, cfg.widths, strides, dilations):
            blocks = []
            for i in range(n):
                blocks.append(block(cin, width, stride if i == 0 else 1, dilation))
                cin = width * block.expansion
            stages.append(nn.Sequential(*blocks))
        self.stages = nn.Sequential(*stages)
        self.out_channels = cin
        _init(self)
        for m in self.modules():
            if isinstance(m, (BasicBlock, Bottleneck)):
                # Each residual branch starts as identity: trains from scratch more stably.
                nn.init.zeros_(m.last_bn.weight)

    def forward(self, x):
        return self.stages(self.pool(self.stem(x)))


def _init(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


class _Net(nn.Module):
    """Shared input handling: [0, 1] RGB (and/or heights in m) in, normalisation and optional noise inside."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.config = cfg
        layout = INPUT_LAYOUTS[cfg.input]
        self.register_buffer("mean", torch.tensor(layout.mean).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(layout.std).view(1, -1, 1, 1), persistent=False)
        self.encoder = Encoder(cfg)

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        c = self.config.channels
        if x.ndim != 4 or x.shape[1] != c:
            raise ValueError(f"expected a (B, {c}, H, W) batch for input {self.config.input!r}, got {tuple(x.shape)}")
        x = ((x - self.mean) / self.std).contiguous(memory_format=torch.channels_last)
        if self.training and self.config.input_noise > 0:
            x = x * (1 + self.config.input_noise * torch.randn_like(x))
        return x


class AffordanceNet(_Net):
    """MetaGrasp's affordance interpreter: full-resolution logits, no upsampling of the output."""

    def __init__(self, cfg: ModelConfig | str = "small"):
        if isinstance(cfg, str):
            cfg = ModelConfig.from_preset(cfg, "metagrasp")
        if cfg.arch != "metagrasp":
            raise DataError(f"AffordanceNet: config.arch is {cfg.arch!r}; use MAGNet (or ModelConfig.build)")
        super().__init__(cfg)
        convs, cin = [], self.encoder.out_channels
        for width in cfg.head_widths:
            convs.append(nn.Conv2d(cin, width, 3, padding=1))
            cin = width
        self.decoder = nn.ModuleList(convs)
        self.refine = nn.Conv2d(cin, N_CLASSES, 5, padding=2)
        _init(self.decoder)
        _init(self.refine)
        self.to(memory_format=torch.channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        y = self.encoder(self.normalise(x))
        last = len(self.decoder) - 1
        for i, conv in enumerate(self.decoder):
            y = F.relu(conv(y), inplace=True)
            if i == last:
                y = F.interpolate(y, size=size, mode="bilinear", align_corners=False)
            else:
                y = F.interpolate(y, scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.refine(y)


class MAGNet(_Net):
    """Zeng et al.'s multi-affordance grasping head: logits at 1/8 resolution, upsampled ×8.

    ``background_loss`` only chooses ``config.class_scale`` (arch ``mag`` vs ``mag-bg``): the
    network is the same, the training signal differs.
    """

    #: Px along the edge of each input whose maps inference sets to 0 (:func:`mgmodel.infer.predict`):
    #: one 1/8-resolution cell, computed over the encoder's padding; the official release masks the
    #: same band before it picks, and unmasked the argmax lands there.
    edge_px = 8

    def __init__(self, cfg: ModelConfig | str = "small", background_loss: bool | None = None):
        if isinstance(cfg, str):
            cfg = ModelConfig.from_preset(cfg, "mag-bg" if background_loss else "mag")
        elif background_loss is not None and background_loss != (cfg.arch == "mag-bg"):
            raise DataError(f"MAGNet: background_loss={background_loss} contradicts config.arch={cfg.arch!r}")
        if cfg.arch == "metagrasp":
            raise DataError("MAGNet: config.arch is 'metagrasp'; use AffordanceNet or arch 'mag'/'mag-bg'")
        super().__init__(cfg)
        c1, c2 = cfg.mag_widths
        self.head = nn.Sequential(nn.Conv2d(self.encoder.out_channels, c1, 1), nn.ReLU(inplace=True),
                                  nn.Conv2d(c1, c2, 1), nn.ReLU(inplace=True), nn.Conv2d(c2, N_CLASSES, 1))
        _init(self.head)
        self.to(memory_format=torch.channels_last)

    @property
    def background_loss(self) -> bool:
        return self.config.class_scale[2] > 0

    def coarse(self, x: torch.Tensor) -> torch.Tensor:
        """Logits at 1/8 of the input resolution (the official MAG trains on 36×36 labels here)."""
        y = self.head(self.encoder(self.normalise(x)))
        return F.interpolate(y, scale_factor=2.0, mode="bilinear", align_corners=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(self.coarse(x), size=x.shape[-2:], mode="bilinear", align_corners=False)


class Ensemble(nn.Module):
    """Networks of one config trained with different seeds, read as one: the mean of their softmax.

    The output is the log of that mean, so ``softmax(ensemble(x))`` is the mean probability and
    every caller that takes logits (inference, the policies) reads an ensemble as it reads one
    network. Averaging narrows the spread between trainings of one recipe (on the yardstick, seeds
    alone moved household singular by ten points). Inference only: it is built from trained
    members and never trained as a whole.
    """

    def __init__(self, members: list[nn.Module]):
        super().__init__()
        if not members:
            raise DataError("ensemble: no members")
        if any(m.config != members[0].config for m in members):
            raise DataError("ensemble: its members must share one model config (arch, preset, sizes)")
        self.members = nn.ModuleList(members)
        self.config = members[0].config

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mean = torch.stack([torch.softmax(m(x).float(), dim=1) for m in self.members]).mean(0)
        return mean.clamp_min_(1e-12).log_()
