"""Bad input ends in a clear error that names the file or key and the problem.

Data (PCD, data_info, calibration, labels, timestamps, short sequences), model inputs and the
command line. Cases already checked elsewhere are not repeated: a folder that is not SPD
layout, missing calib/PCD files, 2x3 rotations, NaN translations, a label without
``3d_location`` and vehicle timestamps going backwards (test_spd.py); truncated PCDs, unknown
DATA encodings, missing x/y/z (test_pcd.py); missing keys, wrong shapes, NaN (test_wam.py);
unknown preset of ``info``, checkpoints of another config for ``evaluate`` and
``train --resume --preset``, ``synth`` into a file path (test_cli.py).
"""
from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
import torch
from utils import COARSE_SENSORS, random_batch

from v2xwam_lite import AugmentConfig, LossWeights, ModelConfig, TrainConfig
from v2xwam_lite.cli import main
from v2xwam_lite.data import EmptySplitError, SPDLayout, read_pcd, write_pcd
from v2xwam_lite.data.samples import SPDDataset
from v2xwam_lite.model.wam import V2XWAM, validate_batch

TINY = ModelConfig.tiny()
COARSE = dict(progress=False, **COARSE_SENSORS)


def _named(path) -> str:
    return re.escape(str(path))


@pytest.fixture(scope="module")
def scenes(spd8_folder):
    """conftest.spd8_folder: two 8 s scenes (0000 and 0001), 3 samples each at H = 4, T = 10."""
    return spd8_folder


@pytest.fixture
def spd(scenes, tmp_path):
    """A private copy of ``scenes`` that a test may damage."""
    return shutil.copytree(scenes, tmp_path / "spd")


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    """One 2 s scene: a valid layout whose only sequence is too short for any sample."""
    from v2xwam_lite.data.synth import synthesize

    root = tmp_path_factory.mktemp("short") / "spd"
    synthesize(root, scenes=1, seed=1, duration_s=2.0, **COARSE)
    return root


def _load(path):
    return json.loads(path.read_text())


def _dump(path, obj):
    path.write_text(json.dumps(obj))


def _dataset(root, split="all", **kw):
    return SPDDataset(root, split=split, grid=TINY.grid, img_size=TINY.img_size, **kw)


# --------------------------------------------------------------------------- PCD
def test_pcd_with_a_binary_header_names_the_file(tmp_path):
    path = tmp_path / "garbage.pcd"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe" + bytes(range(256)))
    with pytest.raises(ValueError, match=_named(path) + r".*garbled PCD header \(non-ASCII"):
        read_pcd(path)


def test_pcd_with_a_corrupt_compressed_stream_names_the_file(tmp_path):
    path = tmp_path / "corrupt.pcd"
    write_pcd(path, np.arange(40, dtype=np.float32).reshape(10, 4), data="binary_compressed")
    raw = bytearray(path.read_bytes())
    start = raw.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n") + 8
    raw[start] = 0x20  # a back reference as the stream's first item: it points before the output
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=_named(path) + ".*corrupt binary_compressed data.*before the start"):
        read_pcd(path)


def test_ascii_pcd_with_a_word_that_is_not_a_number_names_the_file(tmp_path):
    path = tmp_path / "words.pcd"
    write_pcd(path, np.ones((3, 4), np.float32), data="ascii")
    head, body = path.read_text().split("DATA ascii\n")
    path.write_text(head + "DATA ascii\n" + body.replace("1 1 1 1\n", "1 one 1 1\n", 1))
    with pytest.raises(ValueError, match=_named(path) + ".*not a number"):
        read_pcd(path)


# --------------------------------------------------------------------------- data_info, calibration, labels
def test_entries_pointing_at_missing_image_and_label_files(spd):
    lay = SPDLayout(spd)
    frame = sorted(lay.vehicle)[0]
    (spd / "vehicle-side" / lay.vehicle[frame]["image_path"]).unlink()
    (spd / "vehicle-side" / lay.vehicle[frame]["label_lidar_std_path"]).unlink()
    info = _named(spd / "vehicle-side/data_info.json")
    with pytest.raises(FileNotFoundError, match=f"image/{frame}.jpg does not exist .*'image_path'.*{info}"):
        lay.image("vehicle", frame)
    with pytest.raises(FileNotFoundError,
                       match=f"label/lidar/{frame}.json does not exist .*'label_lidar_std_path'"):
        lay.labels("vehicle", frame)


_EYE = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]


@pytest.mark.parametrize("content, problem", [
    ({"rotation": [[1.0, 0.0, 0.0], [0.0, float("inf"), 0.0], [0.0, 0.0, 1.0]], "translation": [0, 0, 0]},
     r"key 'rotation': holds non-finite values"),
    ({"rotation": _EYE, "translation": [1.0, 2.0, 3.0, 4.0]}, r"key 'translation': shape \(4,\) is not"),
    ({"rotation": [[2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 2.0]], "translation": [0, 0, 0]},
     r"key 'rotation' is not a rotation \(determinant 8.000\)"),
    ({"translation": [0, 0, 0]}, r"missing key 'rotation' or 'translation'"),
    ({"rotation": "identity", "translation": [0, 0, 0]}, r"key 'rotation': not a numeric matrix"),
])
def test_bad_infrastructure_calibration_names_file_key_and_problem(spd, content, problem):
    lay = SPDLayout(spd)
    frame = sorted(lay.infra)[0]
    path = spd / "infrastructure-side" / lay.infra[frame]["calib_virtuallidar_to_world_path"]
    _dump(path, content)   # json.dumps writes inf as the token Infinity, which json.load reads back
    with pytest.raises(ValueError, match=_named(path) + ": " + problem):
        lay.infra_lidar_to_world(frame)


def test_cooperative_label_without_3d_location_fails_the_sample_naming_the_file(spd):
    ds = _dataset(spd, verbose=False)
    frame = ds.specs[0].frame
    path = spd / "cooperative" / "label" / f"{frame}.json"
    labels = _load(path)
    del labels[0]["3d_location"]
    _dump(path, labels)
    with pytest.raises(ValueError, match=_named(path) + r": object 0: missing key '3d_location'"):
        ds[0]


def test_infrastructure_timestamps_going_backwards(spd):
    path = spd / "infrastructure-side" / "data_info.json"
    recs = sorted(_load(path), key=lambda r: r["frame_id"])
    a, b = recs[2], recs[3]                                   # same sequence, consecutive frame ids
    assert a["sequence_id"] == b["sequence_id"]
    a["pointcloud_timestamp"], b["pointcloud_timestamp"] = (b["pointcloud_timestamp"],
                                                            a["pointcloud_timestamp"])
    _dump(path, recs)
    with pytest.raises(ValueError, match=_named(path)
                       + r": key 'pointcloud_timestamp' goes backwards in sequence "
                                       f"{a['sequence_id']}: frame {b['frame_id']}"):
        SPDLayout(spd)


def test_timestamp_that_is_not_microseconds_names_file_frame_and_key(spd):
    path = spd / "vehicle-side" / "data_info.json"
    recs = _load(path)
    recs[1]["pointcloud_timestamp"] = "1626155122.5"
    _dump(path, recs)
    with pytest.raises(ValueError, match=_named(path) + f": frame {recs[1]['frame_id']} key "
                                       "'pointcloud_timestamp': timestamp must be a string of microseconds"):
        SPDLayout(spd)


def test_short_sequence_is_skipped_with_a_printed_count(spd, capsys):
    path = spd / "vehicle-side" / "data_info.json"
    recs = _load(path)
    seq1 = sorted(r["frame_id"] for r in recs if r["sequence_id"] == "0001")
    _dump(path, [r for r in recs if r["sequence_id"] == "0000" or r["frame_id"] in seq1[:6]])  # 2.5 s left
    ds = _dataset(spd, verbose=True)
    printed = capsys.readouterr().out
    assert ds.short_sequences == ["0001"] and {s.sequence for s in ds.specs} == {"0000"} and len(ds) == 3
    assert "1 sequence(s) too short for 4 history and 10 future steps at 0.5 s (0001) (skipped)" in printed
    assert str(spd) in printed


def test_folder_whose_sequences_are_all_too_short(short):
    too_short = r" for split 'all': 1 sequence\(s\) too short .*\(0000\)"
    with pytest.raises(EmptySplitError, match=_named(short) + too_short):
        _dataset(short, verbose=False)
    assert issubclass(EmptySplitError, ValueError)


# --------------------------------------------------------------------------- model inputs
@pytest.mark.parametrize("key, value", [("img_ego", float("inf")), ("bev_inf", -float("inf")),
                                        ("ego_hist", float("inf")), ("pair_geometry", float("nan")),
                                        ("drivable", -float("inf"))])
def test_non_finite_input_names_the_key(key, value):
    batch = random_batch(TINY)
    bad = batch[key].clone()
    bad.view(-1)[bad.numel() // 2] = value
    with pytest.raises(ValueError, match=re.escape(f"batch[{key!r}] contains non-finite values")):
        validate_batch(dict(batch, **{key: bad}), TINY)


@pytest.mark.parametrize("damage, key", [
    (lambda b: b.pop("ego_state"), "ego_state"),
    (lambda b: b.update(bev_ego=b["bev_ego"][:, :3]), "bev_ego"),
    (lambda b: b.update(img_inf=b["img_inf"].double()), "img_inf"),
    (lambda b: b["ego_state"].__setitem__((0, 0), float("nan")), "ego_state"),
])
def test_bad_batch_is_rejected_before_any_module_runs(damage, key):
    torch.manual_seed(0)
    model = V2XWAM(TINY)
    ran = []
    for name, module in model.named_children():
        module.register_forward_pre_hook(lambda m, args, name=name: ran.append(name))
    batch = random_batch(TINY)
    damage(batch)
    with pytest.raises(ValueError, match=key):
        model(batch)
    assert ran == []
    model(random_batch(TINY))                                 # the same model runs on a good batch
    assert ran


# --------------------------------------------------------------------------- command line
def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    state = V2XWAM(TINY).state_dict()
    torch.save({"model": state, "ema": {"shadow": state},
                "configs": {"model": TINY.to_dict(), "train": TrainConfig().to_dict(),
                            "augment": AugmentConfig().to_dict(), "loss": LossWeights().to_dict()}}, path)
    return path


def test_unknown_preset_for_train_and_evaluate(short, tiny_ckpt, tmp_path, capsys):
    assert main(["train", "--data", str(short), "--preset", "huge", "--out", str(tmp_path / "run")]) == 2
    line = _one_error_line(capsys)
    assert "'huge'" in line and "paper" in line and "lite" in line and "tiny" in line
    assert main(["evaluate", "--ckpt", str(tiny_ckpt), "--preset", "gigantic", "--data", str(short)]) == 2
    assert "'gigantic'" in _one_error_line(capsys)


def test_unwritable_output_folder_for_train_and_evaluate(short, tiny_ckpt, tmp_path, capsys):
    (tmp_path / "file").write_text("a file, not a folder")
    out = tmp_path / "file" / "run"
    assert main(["train", "--data", str(short), "--preset", "tiny", "--out", str(out)]) == 2
    line = _one_error_line(capsys)
    assert f"cannot write to output folder {out}" in line and "--out" in line
    assert main(["evaluate", "--ckpt", str(tiny_ckpt), "--data", str(short), "--split", "all",
                 "--out", str(out)]) == 2
    assert f"cannot write to output folder {out}" in _one_error_line(capsys)


def test_data_folder_without_samples_for_train_and_evaluate(short, tiny_ckpt, tmp_path, capsys):
    assert main(["train", "--data", str(short), "--preset", "tiny", "--out", str(tmp_path / "run"),
                 "--train-split", "all", "--val-split", "", "--no-progress"]) == 2
    line = _one_error_line(capsys)
    assert (f"no samples in {short} for split 'all'" in line
            and "too short for 4 history and 10 future" in line)
    assert main(["evaluate", "--ckpt", str(tiny_ckpt), "--data", str(short), "--split", "all",
                 "--out", str(tmp_path / "ev"), "--no-figures"]) == 2
    assert f"no samples in {short} for split 'all'" in _one_error_line(capsys)


def test_resume_with_another_config_lists_the_shape_mismatches(scenes, tiny_ckpt, tmp_path, capsys):
    assert main(["train", "--data", str(scenes), "--out", str(tmp_path / "run"), "--resume", str(tiny_ckpt),
                 "--set", "d_model=16", "--no-progress"]) == 2
    line = _one_error_line(capsys)
    assert ("tiny.pt" in line and "tensors differ" in line and "checkpoint (32," in line
            and "vs model (16," in line)
    assert "and" in line and "more" in line and len(line) < 1200          # the first few, then a count
