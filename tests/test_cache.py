"""The sample cache: entries stay inside the cache folder; an edited source file rebuilds its entries."""
from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from utils import COARSE_SENSORS

from v2xwam_lite.config import ModelConfig
from v2xwam_lite.data import read_pcd, write_pcd
from v2xwam_lite.data.cache import cache_path, sample_sources
from v2xwam_lite.data.samples import SPDDataset

TINY = ModelConfig.tiny()
DIGEST = "0123456789abcdef"


def _dataset(root, cache) -> SPDDataset:
    return SPDDataset(root, split="all", grid=TINY.grid, img_size=TINY.img_size, cache_dir=cache,
                      verbose=False)


def _same_sample(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and a["meta"] == b["meta"] and all(
        torch.equal(a[k], b[k]) for k in a if k != "meta")


@pytest.fixture
def spd(spd_folder, tmp_path):
    """A private copy of the shared synthetic folder that a test may edit."""
    return shutil.copytree(spd_folder, tmp_path / "spd")


# --------------------------------------------------------------------------- entry names
@pytest.mark.parametrize("sequence, frame", [("../../x", "000015"), ("/etc/x", "000015"), ("0000", "../../y"),
                                             ("a\\..\\..\\b", "c:d"), ("..", "."), ("séq", "\x00")])
def test_entry_lies_directly_in_the_cache_folder_whatever_the_ids_hold(tmp_path, sequence, frame):
    path = cache_path(tmp_path / "cache", sequence, frame, DIGEST)
    assert path.parent == tmp_path / "cache" and path.name.endswith(f"_{DIGEST}.pt")
    assert "/" not in path.name and "\\" not in path.name and "\x00" not in path.name


def test_plain_ids_keep_their_names_and_distinct_ids_never_share_an_entry(tmp_path):
    assert cache_path(tmp_path, "0000", "000015", DIGEST).name == f"0000_000015_{DIGEST}.pt"
    # "_" joins the two ids, so an id holding "_" is encoded: (a_b, c) and (a, b_c) stay apart
    names = {cache_path(tmp_path, s, f, DIGEST).name for s, f in [("a_b", "c"), ("a", "b_c"), ("a%5Fb", "c")]}
    assert len(names) == 3
    long = cache_path(tmp_path, "s" * 400, "f" * 400, DIGEST)
    assert len(long.name) <= 200 and long != cache_path(tmp_path, "s" * 399 + "t", "f" * 400, DIGEST)


def test_a_sample_with_path_like_ids_writes_nothing_outside_the_cache(spd_folder, tmp_path):
    cache = tmp_path / "deep" / "er" / "cache"
    ds = _dataset(spd_folder, cache)
    ds.specs[0] = dataclasses.replace(ds.specs[0], sequence="../../escaped")
    ds.specs[1] = dataclasses.replace(ds.specs[1], sequence=str(tmp_path / "absolute" / "x"))
    first = [ds[0], ds[1]]
    written = sorted(p for p in tmp_path.rglob("*") if p.is_file())
    assert written and all(p.parent == cache for p in written), written
    folders = {p for p in tmp_path.rglob("*") if p.is_dir()}
    assert folders == {tmp_path / "deep", tmp_path / "deep" / "er", cache}, folders
    again = [ds[0], ds[1]]                                     # and the entries are found again
    assert all(_same_sample(a, b) for a, b in zip(first, again))
    assert len(list(cache.glob("*.pt"))) == 2


# --------------------------------------------------------------------------- source files
def test_sources_name_every_file_the_sample_reads(spd_folder):
    ds = _dataset(spd_folder, None)
    spec = ds.specs[0]
    files = sample_sources(ds.layout, spec)
    assert len(files) == len(set(files)) and all(p.is_file() for p in files)
    names = {p.relative_to(spd_folder).as_posix() for p in files}
    assert {"vehicle-side/data_info.json", "infrastructure-side/data_info.json",
            "cooperative/data_info.json", f"maps/{spec.map_name}.json"} <= names
    labels = {f"cooperative/label/{f}.json" for f in [spec.frame, spec.state[-2], *spec.future]}
    assert labels <= names
    rec = ds.layout.vehicle
    clouds = {"vehicle-side/" + rec[f]["pointcloud_path"] for f in spec.history}
    assert clouds <= names and "vehicle-side/" + rec[spec.frame]["image_path"] in names
    poses = {"vehicle-side/" + rec[f][k] for f in [*spec.history, *spec.future, spec.destination]
             for k in ("calib_lidar_to_novatel_path", "calib_novatel_to_world_path")}
    assert poses <= names
    infra = ds.layout.infra
    assert {"infrastructure-side/" + infra[f]["pointcloud_path"] for f in spec.infra_history if f} <= names
    assert "infrastructure-side/" + infra[spec.infra]["image_path"] in names


def test_unchanged_files_serve_the_cached_entry(spd, tmp_path):
    """The entry is used when nothing changed: a poisoned entry with a valid stamp shows."""
    ds = _dataset(spd, tmp_path / "cache")
    ds[0]
    path = ds.cache_path(0)
    entry = torch.load(path, weights_only=True)
    entry["sample"]["occ"] = torch.full_like(entry["sample"]["occ"], 0.25)
    torch.save(entry, path)
    assert torch.all(_dataset(spd, tmp_path / "cache")[0]["occ"] == 0.25)


def _move_boxes(path, dx: float) -> None:
    boxes = json.loads(path.read_text())
    for b in boxes:
        b["3d_location"]["x"] += dx
    path.write_text(json.dumps(boxes))


def _shift_cloud(path, dx: float) -> None:
    pts = read_pcd(path)
    write_pcd(path, pts + np.array([dx, 0.0, 0.0, 0.0], dtype=np.float32))


@pytest.mark.parametrize("edit", ["labels", "cloud"])
def test_source_file_edited_in_place_rebuilds_the_entry(spd, tmp_path, edit):
    cache = tmp_path / "cache"
    ds = _dataset(spd, cache)
    old = ds[0]
    spec = ds.specs[0]
    if edit == "labels":                                      # every label file of the sample moved 4 m
        for f in dict.fromkeys([spec.frame, spec.state[-2], *spec.future]):
            _move_boxes(spd / "cooperative" / "label" / f"{f}.json", 4.0)
    else:                                                     # the current ego sweep moved 4 m
        _shift_cloud(spd / "vehicle-side" / ds.layout.vehicle[spec.frame]["pointcloud_path"], 4.0)
    fresh = _dataset(spd, None)[0]
    assert not _same_sample(old, fresh)                       # the edit changes the sample
    assert _same_sample(_dataset(spd, cache)[0], fresh)       # and the cache serves the new one
    assert torch.load(ds.cache_path(0), weights_only=True)["key"] == [spec.sequence, spec.frame]
    assert not list(cache.glob("*.tmp"))


@pytest.mark.slow
def test_synth_overwrite_into_the_same_folder_serves_the_new_samples(tmp_path):
    from v2xwam_lite.data.synth import synthesize

    root, cache = tmp_path / "spd", tmp_path / "cache"
    synthesize(root, scenes=2, seed=0, duration_s=7.5, progress=False, **COARSE_SENSORS)
    old = _dataset(root, cache)[0]
    synthesize(root, scenes=2, seed=5, duration_s=7.5, overwrite=True, progress=False, **COARSE_SENSORS)
    fresh = _dataset(root, None)[0]
    assert not _same_sample(old, fresh)
    assert _same_sample(_dataset(root, cache)[0], fresh)
