"""The on-disk sample cache: one torch file per built sample, used only while what shaped it is unchanged.

An entry is ``{"version", "config_hash", "key": [sequence, vehicle frame], "sources", "sample"}`` at
``cache_dir / {sequence}_{vehicle frame}_{config hash}.pt``. It is used only when all four of version,
config hash, key and sources match; anything else (absent, unreadable, stale, another frame, a source
file changed) is rebuilt and written again, atomically (a temporary file in the folder, then a rename).

* The config hash (:func:`config_hash`) covers what shapes a sample from given files: grid, H, T,
  step, image size, tau_c, the frame-matching tolerances, the dataset folder and
  :data:`CACHE_VERSION`.
* The sources stamp (:func:`sources_stamp`) covers the files themselves: the size, modification
  time (ns) and inode of every file the sample is built from (:func:`sample_sources`: the three
  data_info.json files, the point clouds, image, calibration, label and map files). Labels edited
  in place, or a folder written again (``synth --overwrite``), change it, and the entry is rebuilt.
  It costs one ``stat`` per file (about 50 for H = 4, T = 10). Not seen: a file rewritten with the
  same size within the file system's timestamp resolution of its previous write, or given back its
  old size and time (``touch -r``); clear the cache folder after such a change.
* File names: the sequence and frame ids enter the name encoded (:func:`name_part`): ASCII letters,
  digits, ``-`` and ``.`` stay, every other character is percent-encoded (``/`` -> ``%2F``,
  ``_`` -> ``%5F``), and a part longer than :data:`MAX_PART` characters is shortened to a prefix and
  a hash. So whatever the ids hold (``../../x``, an absolute path, a backslash, a NUL), the entry
  lies directly inside ``cache_dir``, and two different (sequence, frame) pairs never share a name.
  Plain ids such as ``0000`` and ``000015`` keep their names.
"""
from __future__ import annotations

import hashlib
import json
import os
import string
import tempfile
from pathlib import Path

import torch

from ..config import GridConfig
from .index import INFRA_MATCH_TOL, MATCH_TOL, SampleSpec
from .spd_read import DATA_INFO, SIDE_DIRS

CACHE_VERSION = 4                       # bump whenever the builder changes what a sample holds
MAX_PART = 80                           # longest encoded id in an entry's name (file names stay < 200)
_KEEP = frozenset(string.ascii_letters + string.digits + "-.")
# the data_info keys of the files a sample reads (SPDDataset.build_inputs, build_targets)
_VEHICLE_POSE = ("calib_lidar_to_novatel_path", "calib_novatel_to_world_path")
_INFRA_POSE = "calib_virtuallidar_to_world_path"


def config_hash(grid: GridConfig, history: int, horizon: int, step_dt: float, img_size: int, tau_c: float,
                root) -> str:
    """Hash of everything that shapes a sample: grid, H, T, step, image size, tau_c, root (16 hex digits)."""
    cfg = {"grid": grid.to_dict(), "history": history, "horizon": horizon,
           "step_dt": step_dt, "img_size": img_size, "tau_c": tau_c,
           "match_tol": [MATCH_TOL, INFRA_MATCH_TOL], "root": str(Path(root).resolve()),
           "version": CACHE_VERSION}
    return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:16]


def name_part(value) -> str:
    """An id as it enters an entry's file name: never a path separator, never ``_`` (see the module doc).

    Letters, digits, ``-`` and ``.`` stay; any other character becomes ``%XX`` per UTF-8 byte; a
    result longer than :data:`MAX_PART` becomes its first ``MAX_PART - 17`` characters, ``~`` and
    16 hex digits of the id's SHA-256 (``~`` is otherwise never produced, so names stay distinct).
    """
    text = str(value)
    raw = text.encode("utf-8", "surrogatepass")
    out = "".join(c if c in _KEEP else "".join(f"%{b:02X}" for b in c.encode("utf-8", "surrogatepass"))
                  for c in text)
    if len(out) > MAX_PART:
        out = out[:MAX_PART - 17] + "~" + hashlib.sha256(raw).hexdigest()[:16]
    return out


def cache_path(cache_dir, sequence: str, frame: str, digest: str) -> Path:
    """cache_dir / {sequence}_{vehicle frame}_{config hash}.pt, the ids encoded by :func:`name_part`."""
    return Path(cache_dir) / f"{name_part(sequence)}_{name_part(frame)}_{name_part(digest)}.pt"


def sample_sources(layout, spec: SampleSpec) -> list[Path]:
    """Every file sample ``spec`` is built from, each once, in a fixed order.

    The three data_info.json files (timestamps, pairs, offsets); vehicle: the current image, the
    history clouds, the pose files of the history, ego-state, future and destination frames;
    infrastructure (with a partner): its image, cloud and pose, and the clouds and poses of its
    history; the cooperative labels of the current, previous-state and future frames; the map.
    A data_info entry without a key adds no file (such a sample is not built).

    Args:
        layout: the dataset's :class:`~v2xwam_lite.data.spd_read.SPDLayout`.
        spec: the sample's :class:`~v2xwam_lite.data.index.SampleSpec`.
    """
    root = layout.root
    files = [root / DATA_INFO[kind] for kind in ("vehicle", "infrastructure", "cooperative")]
    records = {"vehicle": layout.vehicle, "infrastructure": layout.infra}

    def add(side: str, frame: str, *keys: str) -> None:
        rec = records[side].get(frame) or {}
        files.extend(root / SIDE_DIRS[side] / str(rec[k]) for k in keys if k in rec)

    add("vehicle", spec.frame, "image_path")
    for f in spec.history:
        add("vehicle", f, "pointcloud_path")
    for f in dict.fromkeys([*spec.history, *spec.state, *spec.future, spec.destination]):
        add("vehicle", f, *_VEHICLE_POSE)
    if spec.infra is not None:
        add("infrastructure", spec.infra, "image_path", "pointcloud_path", _INFRA_POSE)
        for f in spec.infra_history:
            if f is not None:
                add("infrastructure", f, "pointcloud_path", _INFRA_POSE)
    labels = root / "cooperative" / "label"
    files.extend(labels / f"{f}.json" for f in dict.fromkeys([spec.frame, spec.state[-2], *spec.future]))
    if spec.map_name:
        files.append(root / "maps" / f"{spec.map_name}.json")
    return list(dict.fromkeys(files))


def sources_stamp(files) -> str:
    """16 hex digits of (path, size, mtime_ns, inode) of each file; an absent file counts as absent."""
    rows = []
    for path in files:
        try:
            st = os.stat(path)
            rows.append([str(path), st.st_size, st.st_mtime_ns, st.st_ino])
        except OSError:
            rows.append([str(path), None])
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()[:16]


def load_cached(path: Path, key: list, digest: str, sources: str | None = None) -> dict | None:
    """The cached sample at ``path``, or None when absent, unreadable, stale, for another ``key``, or
    stamped with other ``sources`` (:func:`sources_stamp`)."""
    if not path.is_file():
        return None
    try:
        entry = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:   # any unreadable file (truncated zip, garbage bytes) is simply rebuilt
        return None
    ok = (isinstance(entry, dict) and entry.get("version") == CACHE_VERSION
          and entry.get("config_hash") == digest and entry.get("sources") == sources
          and entry.get("key") == list(key) and isinstance(entry.get("sample"), dict))
    return entry["sample"] if ok else None


def save_cached(path: Path, key: list, digest: str, sample: dict, sources: str | None = None) -> None:
    """Write the entry atomically: a temporary file next to ``path``, then rename it over the entry."""
    path.parent.mkdir(parents=True, exist_ok=True)
    entry = {"version": CACHE_VERSION, "config_hash": digest, "key": list(key), "sources": sources,
             "sample": sample}
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(entry, f)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
