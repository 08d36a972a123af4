"""Checkpoint files: what a load refuses before it allocates or builds anything, and the
temporary files that a killed save leaves behind.

Every refusal is one ValueError naming the file and the key. The model a stored config builds
is compared with the stored tensors on the meta device, so a config that claims a huge model
costs nothing to reject.
"""
from __future__ import annotations

import fcntl
import io
import os
import re
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch

from v2xwam_lite import cli, evaluate
from v2xwam_lite.checkpoint import (
    MAX_UNZIP_RATIO,
    CheckpointMismatchError,
    atomic_torch_save,
    load_checkpoint,
    model_shapes,
)
from v2xwam_lite.cli import main
from v2xwam_lite.config import AugmentConfig, LossWeights, ModelConfig, TrainConfig
from v2xwam_lite.model.wam import V2XWAM

ROOT = Path(__file__).resolve().parents[1]
TINY = ModelConfig.tiny()


@pytest.fixture(scope="module")
def state():
    torch.manual_seed(0)
    return V2XWAM(TINY).state_dict()


def _checkpoint(state, model=None, **sections) -> dict:
    configs = {"model": TINY.to_dict() if model is None else model, "train": TrainConfig().to_dict(),
               "augment": AugmentConfig().to_dict(), "loss": LossWeights().to_dict()}
    configs.update(sections)
    return {"model": state, "ema": {"shadow": state}, "configs": configs}


def _save(path: Path, obj) -> Path:
    torch.save(obj, path)
    return path


def _named(path) -> str:
    return re.escape(str(path))


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def _deflated(obj, path: Path) -> Path:
    """``obj`` saved by torch.save, then every zip member deflated (torch.load reads such archives)."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    with zipfile.ZipFile(buf) as src, zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info.filename))
    return path


# --------------------------------------------------------------------------- the archive
def test_small_zip_declaring_a_large_checkpoint_is_refused_before_torch_load(tmp_path, monkeypatch, state):
    bomb = _deflated({"model": {"pad": torch.zeros(4 << 20)}, "configs": {}}, tmp_path / "bomb.pt")  # 16 MiB
    assert bomb.stat().st_size < 64 << 10                                   # zeros deflate 1000:1
    fine = _deflated(_checkpoint(state), tmp_path / "deflated.pt")          # float weights hardly shrink
    assert load_checkpoint(fine)["configs"]["model"] == TINY.to_dict()

    def no_load(*args, **kwargs):
        raise AssertionError("torch.load ran on the archive")

    monkeypatch.setattr(torch, "load", no_load)
    expected = f": its zip members declare .*\\({MAX_UNZIP_RATIO}x its size"
    with pytest.raises(ValueError, match=_named(bomb) + expected):
        load_checkpoint(bomb)


# --------------------------------------------------------------------------- the stored configs
def _guard_builds(monkeypatch, limit: int = 4096):
    """Fail, instead of allocating, where evaluate or the command line would build a huge model."""
    def guarded(cfg, *args, **kwargs):
        if cfg.d_model > limit:
            raise AssertionError(f"a model of d_model {cfg.d_model} was built")
        return V2XWAM(cfg, *args, **kwargs)

    for module in (evaluate, cli):
        monkeypatch.setattr(module, "V2XWAM", guarded, raising=False)


def test_stored_config_beyond_sane_limits_is_refused_before_a_model_is_built(tmp_path, monkeypatch, state,
                                                                               capsys):
    path = _save(tmp_path / "huge.pt", _checkpoint(state, model=TINY.replace(d_model=16384).to_dict()))
    _guard_builds(monkeypatch)
    expected = _named(path) + r": key 'configs\.model\.d_model' is 16384, more than"
    with pytest.raises(ValueError, match=expected):
        load_checkpoint(path)
    with pytest.raises(ValueError, match=expected):
        evaluate.model_from_checkpoint(path)
    assert main(["evaluate", "--ckpt", str(path)]) == 2
    line = _one_error_line(capsys)
    assert str(path) in line and "configs.model.d_model" in line


def test_stored_config_that_does_not_fit_the_stored_tensors_is_refused(tmp_path, state):
    path = _save(tmp_path / "wide.pt", _checkpoint(state, model=TINY.replace(d_model=64).to_dict()))
    expected = r": its stored model config does not fit its own tensors \(key 'model'; \d+ tensors differ: "
    with pytest.raises(CheckpointMismatchError, match=_named(path) + expected + r".*\(32,.*\(64,"):
        load_checkpoint(path)


@pytest.mark.parametrize("section, key", [("model", "warp_drive"), ("train", "turbo"), ("loss", "bonus"),
                                          ("augment", "glitter")])
def test_stored_config_key_this_version_lacks_names_key_and_file(tmp_path, state, capsys, section, key):
    obj = _checkpoint(state)
    obj["configs"][section] = {**obj["configs"][section], key: 1}
    path = _save(tmp_path / "newer.pt", obj)
    with pytest.raises(ValueError, match=_named(path) + f": key 'configs.{section}.{key}' is not a "):
        load_checkpoint(path)
    assert main(["evaluate", "--ckpt", str(path)]) == 2
    line = _one_error_line(capsys)
    assert str(path) in line and f"configs.{section}.{key}" in line


def test_nested_grid_key_this_version_lacks_names_the_full_key(tmp_path, state):
    path = _save(tmp_path / "grid.pt", _checkpoint(state, model={**TINY.to_dict(),
                                                                 "grid": {**TINY.grid.to_dict(), "nz": 8}}))
    with pytest.raises(ValueError,
                       match=_named(path) + r": key 'configs\.model\.grid\.nz' is not a GridConfig"):
        load_checkpoint(path)


@pytest.mark.parametrize("key, value", [("d_model", "32"), ("heads", 2.0), ("use_infra", "yes"),
                                        ("tau_c", float("nan")), ("s_res", [20.0, "far"]), ("history", True)])
def test_stored_config_value_of_the_wrong_type_names_the_key(tmp_path, state, key, value):
    path = _save(tmp_path / "typed.pt", _checkpoint(state, model={**TINY.to_dict(), key: value}))
    with pytest.raises(ValueError, match=_named(path) + re.escape(f": key 'configs.model.{key}'")):
        load_checkpoint(path)


@pytest.mark.parametrize("configs, key", [
    ({"model": TINY.to_dict()}, "configs.train"),
    ({"model": TINY.to_dict(), "train": [], "loss": {}}, "configs.train"),
    ("tiny", "configs")])
def test_configs_missing_a_section_name_the_key(tmp_path, state, configs, key):
    path = _save(tmp_path / "partial.pt", {"model": state, "ema": {"shadow": state}, "configs": configs})
    with pytest.raises(ValueError, match=_named(path) + f": key '{re.escape(key)}'"):
        load_checkpoint(path)


# --------------------------------------------------------------------------- the stored tensors
@pytest.mark.parametrize("where", ["model", "ema"])
def test_checkpoint_with_a_non_finite_weight_names_the_tensor(tmp_path, state, where):
    name = next(k for k, v in state.items() if v.is_floating_point() and v.numel() > 1)
    bad = {**state, name: state[name].clone()}
    bad[name].view(-1)[1] = float("nan")
    obj = _checkpoint(state)
    if where == "model":
        obj["model"] = bad
    else:
        obj["ema"] = {"shadow": bad}
    path = _save(tmp_path / "nan.pt", obj)
    key = f"model.{name}" if where == "model" else f"ema.shadow.{name}"
    with pytest.raises(ValueError,
                       match=_named(path) + f": tensor '{re.escape(key)}' holds 1 non-finite value"):
        load_checkpoint(path)


@pytest.mark.parametrize("cfg", [
    ModelConfig.tiny(), ModelConfig.lite(), ModelConfig.paper(),
    ModelConfig.tiny().replace(dense_fusion=True, use_infra=False),
    ModelConfig.tiny().replace(temporal=False, coupling=False, flow_transport=False,
                               action_conditioning=False, reliability=False)],
    ids=["tiny", "lite", "paper", "dense_ego_only", "ablated"])
def test_meta_shapes_equal_the_shapes_of_a_built_model(cfg):
    torch.manual_seed(0)
    built = {k: tuple(v.shape) for k, v in V2XWAM(cfg).state_dict().items()}
    assert model_shapes(cfg) == built


def test_every_shipped_checkpoint_passes_the_checks():
    paths = sorted((ROOT / "data_samples" / "checkpoints").rglob("*.pt"))
    assert len(paths) >= 2
    for path in paths:
        assert set(load_checkpoint(path)["configs"]) >= {"model", "train", "loss"}, path


# --------------------------------------------------------------------------- temporary files of a killed save
def _dead_pid() -> int:
    """The id of a process that has exited (and been reaped)."""
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True)
    return int(proc.stdout)


def test_stale_temporaries_of_the_same_target_are_removed_on_the_next_save(tmp_path):
    target = tmp_path / "last.pt"
    dead = _dead_pid()
    stale = tmp_path / f".last.pt.tmp-{dead}"                    # a save killed between write and rename
    stale.write_bytes(b"half a checkpoint")
    live = tmp_path / f".last.pt.tmp-{os.getppid()}"             # its writer still runs
    live.write_bytes(b"being written")
    locked = tmp_path / f".last.pt.tmp-{_dead_pid()}"            # its id is gone, but a writer holds its lock
    locked.write_bytes(b"being written elsewhere")
    other = tmp_path / f".best.pt.tmp-{dead}"                    # another target's
    other.write_bytes(b"not ours to judge now")
    lookalike = tmp_path / ".last.pt.tmp-notapid"
    lookalike.write_bytes(b"not a temporary of ours")
    with open(locked, "rb") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        atomic_torch_save({"step": 1}, target)
    assert torch.load(target, weights_only=True) == {"step": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["last.pt", live.name, locked.name, other.name, lookalike.name])
    atomic_torch_save({"step": 2}, target)                       # the lock is free now
    assert not locked.exists() and live.exists()


_STUCK_SAVE = """
import sys, time
import torch
from v2xwam_lite import checkpoint

def stuck(obj, f):
    f.write(b"the first bytes of a checkpoint")
    f.flush()
    print("writing", flush=True)
    time.sleep(120)

torch.save = stuck
checkpoint.atomic_torch_save({"step": 1}, sys.argv[1])
"""


@pytest.mark.slow
def test_temporary_of_a_sigkilled_save_is_removed_by_the_next_save(tmp_path):
    target = tmp_path / "last.pt"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", _STUCK_SAVE, str(target)], stdout=subprocess.PIPE, env=env,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "writing"
        temp = tmp_path / f".last.pt.tmp-{proc.pid}"
        assert temp.is_file()
        atomic_torch_save({"step": 2}, target)                   # the writer is alive: its file stays
        assert temp.is_file()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    atomic_torch_save({"step": 3}, target)
    assert not temp.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]
    assert torch.load(target, weights_only=True) == {"step": 3}


# --------------------------------------------------------------------------- the torch requirement
def _version(text: str) -> tuple:
    return tuple(int(p) for p in re.match(r"\d+(\.\d+)*", text).group(0).split("."))


def test_dependencies_require_a_torch_whose_weights_only_load_is_safe():
    """torch.load(weights_only=True) runs code from a crafted file before torch 2.6 (CVE-2025-32434)."""
    tomllib = pytest.importorskip("tomllib", reason="tomllib is in the standard library from Python 3.11")
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    torch_req = [d for d in deps if re.match(r"torch\b", d)]
    assert len(torch_req) == 1, deps
    floor = re.fullmatch(r"torch\s*>=\s*([\d.]+)", torch_req[0].replace(" ", ""))
    assert floor and _version(floor.group(1)) >= (2, 6), torch_req
    pinned = re.search(r"^torch==([\d.]+)", (ROOT / "environment.txt").read_text(), re.M)
    assert pinned and _version(pinned.group(1)) >= _version(floor.group(1))
    assert _version(torch.__version__) >= _version(floor.group(1))
