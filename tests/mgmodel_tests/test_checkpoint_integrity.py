"""A damaged checkpoint is found before it is used, and an image too large to infer is refused before it runs.

The damage is real: one byte of one weight tensor flipped inside the zip archive, as a bad disk or an
interrupted copy leaves it (torch's reader never compares the members' CRCs, so it loaded silently)."""

from __future__ import annotations

import datetime
import math
import shutil
import struct
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from metagrasp.cli import main
from mgdata.errors import DataError
from mgdata.machine import available_memory
from mgmodel.checkpoint import load_checkpoint, load_model
from mgmodel.pretrained import resolve
from mgmodel.trainer.resources import MAX_INFERENCE_BYTES_PER_PIXEL, inference_bytes
from runs import one_line

SHIPPED = resolve("pretrained")


def flip_weight_byte(src: Path, dst: Path) -> str:
    """Copy ``src`` to ``dst`` with one byte flipped in the middle of its largest tensor; that member's name."""
    shutil.copyfile(src, dst)
    with zipfile.ZipFile(dst) as z:
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    with open(dst, "r+b") as f:
        f.seek(info.header_offset + 26)
        name_len, extra_len = struct.unpack("<HH", f.read(4))
        at = info.header_offset + 30 + name_len + extra_len + info.file_size // 2
        f.seek(at)
        byte = f.read(1)[0]
        f.seek(at)
        f.write(bytes([byte ^ 0x40]))
    return info.filename.split("/", 1)[1]


@pytest.fixture(scope="module")
def damaged(tmp_path_factory) -> tuple[Path, str]:
    path = tmp_path_factory.mktemp("ckpt") / "best.pt"
    return path, flip_weight_byte(SHIPPED, path)


def test_a_flipped_weight_byte_is_refused_naming_the_file_and_the_member(damaged):
    path, member = damaged
    state = torch.load(path, weights_only=True)["model_state"]  # torch alone reads it without a word
    assert state
    with pytest.raises(DataError, match=rf"{path}: damaged: member {member} fails its CRC-32 check"):
        load_model(path)


def test_predict_with_a_damaged_checkpoint_is_one_line_and_writes_nothing(damaged, tmp_path, capsys):
    path, member = damaged
    image = tmp_path / "scene.png"
    cv2.imwrite(str(image), np.full((224, 224, 3), 128, np.uint8))
    out = tmp_path / "pred.png"
    assert main(["predict", str(image), "--checkpoint", str(path), "--out", str(out)]) == 2
    assert f"member {member} fails its CRC-32 check" in one_line(capsys)
    assert not out.exists()


def test_evaluate_failing_after_its_outputs_were_claimed_leaves_no_folder_it_made(damaged, tmp_path, capsys):
    path, member = damaged
    out, record = tmp_path / "new" / "eval", tmp_path / "rec" / "trials.mcap"
    (tmp_path / "kept").mkdir()
    argv = ["evaluate", "--policy", "network", "--checkpoint", f"network={path}", "--scenario", "singular",
            "--objects", "household", "--out", str(out), "--record", str(record)]
    assert main(argv) == 2
    assert f"member {member} fails its CRC-32 check" in one_line(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept"]  # the folders it made are gone, others stay


def test_validate_takes_a_checkpoint_ok_or_invalid_naming_the_damage(damaged, capsys):
    path, member = damaged
    assert main(["validate", str(SHIPPED)]) == 0
    assert capsys.readouterr().out.startswith(f"ok {SHIPPED}: checkpoint archive, ")
    assert main(["validate", str(path)]) == 1
    assert capsys.readouterr().out.strip() == (f"INVALID {path}: damaged: member {member} fails its CRC-32 check; "
                                               "the file changed after it was written (restore a copy or write it "
                                               "again)")


def test_validate_calls_a_cut_checkpoint_invalid(tmp_path, capsys):
    cut = tmp_path / "last.pt"
    cut.write_bytes(SHIPPED.read_bytes()[:100_000])
    assert main(["validate", str(cut)]) == 1
    assert capsys.readouterr().out.startswith(f"INVALID {cut}: not a readable zip archive")


def test_the_shipped_network_still_loads(tmp_path):
    model, ckpt = load_model(SHIPPED)
    assert ckpt["model_config"].arch == "metagrasp" and not model.training


def test_a_pickled_object_is_named_in_a_whole_message(tmp_path):
    path = tmp_path / "pickled.pt"
    torch.save({"format": "metagrasp.checkpoint", "when": datetime.date(2020, 1, 1)}, path)
    with pytest.raises(DataError) as e:
        load_checkpoint(path)
    assert str(e.value) == (f"{path}: not a metagrasp checkpoint: it holds a pickled datetime.date, which is never "
                            "loaded (only tensors and plain containers are: unpickling objects could run code)")


def test_weights_that_do_not_fit_say_which_shortened_at_a_word(tmp_path):
    ckpt = torch.load(SHIPPED, weights_only=True)
    ckpt["model_config"]["widths"] = [16, 32, 64, 256]
    path = tmp_path / "misfit.pt"
    torch.save(ckpt, path)
    with pytest.raises(DataError) as e:
        load_model(path)
    message = str(e.value)
    assert message.startswith(f"{path}: the weights do not fit the model config (Error(s) in loading state_dict "
                              "for AffordanceNet: size mismatch for encoder.stages.3.0.conv1.weight: "), message
    assert message.endswith(" …)") and "\n" not in message and len(message) - len(str(path)) < 400, message


def test_the_inference_estimate_bounds_every_preset_under_the_quick_skip():
    from mgmodel.choices import ARCHS, PRESETS
    from mgmodel.nets import ModelConfig

    for arch in ARCHS:
        for preset in PRESETS:
            with torch.device("meta"):  # shapes only: the estimate never touches the weights
                net = ModelConfig.from_preset(preset, arch, input_size=48).build()
            assert 0 < inference_bytes(net, 48, 48) / 48**2 <= MAX_INFERENCE_BYTES_PER_PIXEL, (arch, preset)


def test_predict_native_refuses_an_image_too_large_to_infer_naming_the_largest_that_fits(tmp_path, capsys):
    available = available_memory()
    side = math.isqrt(available // 1500) if available else 0  # the shipped network needs over 2,000 B a pixel
    if not side or side > 8000:
        pytest.skip(f"{available} bytes free: an image that cannot fit would be too large to write here")
    image = tmp_path / "huge.png"
    cv2.imwrite(str(image), np.full((side, side, 3), 128, np.uint8))
    depth = []  # the depth image a network that sees depth needs beside the colour one
    if load_checkpoint(SHIPPED)["model_config"].input != "rgb":
        np.save(tmp_path / "huge.npy", np.full((side, side), 0.7, np.float32))
        depth = ["--depth", str(tmp_path / "huge.npy")]
    out = tmp_path / "pred.png"
    assert main(["predict", str(image), "--checkpoint", "pretrained", "--out", str(out), *depth,
                 "--size-mismatch", "native"]) == 2
    message = one_line(capsys)
    fits = int(message.split("images up to about ")[1].split("x")[0])
    assert f"a {side}x{side} image needs about" in message and "pass --size-mismatch resize" in message, message
    assert 0.5 * side < fits < side, message
    assert not out.exists()
