"""The values mgmodel's options take, importable without torch: the verbs offer them, the code checks them."""

from __future__ import annotations

from mgdata.datasets.sampler import AUGMENT_MODES

__all__ = ["AMP_MODES", "ARCHS", "AUGMENT_CHOICES", "DEVICES", "INPUTS", "PRESETS", "REDUCTIONS", "SIZE_MISMATCH",
           "TTA"]

ARCHS = ("metagrasp", "mag", "mag-bg")
PRESETS = ("small", "full")
#: What the network sees: the colour image (the paper's), colour and depth, or depth alone (mgmodel.depth).
INPUTS = ("rgb", "rgbd", "depth")
REDUCTIONS = ("official", "labeled", "weight", "sum")  # loss normalisations (mgmodel.loss)
AMP_MODES = ("auto", "off", "bf16", "fp16")
DEVICES = ("auto", "cpu", "cuda")
#: The loader's AUGMENT_MODES as a command line and a run config spell them ("none" for False), and
#: "flip": the flip-only ablation of the 22x augmentation (no ±5° rotations).
AUGMENT_CHOICES = (*(mode or "none" for mode in AUGMENT_MODES), "flip")
#: What ``predict`` does with an image of another size than the network was trained on.
SIZE_MISMATCH = ("refuse", "resize", "native")
#: Test-time augmentation of 16-rotation inference: none (the paper's), or flip — each rotated image also
#: upside down, the maps flipped back and averaged (the training's flip augmentation, at inference).
TTA = ("none", "flip")
