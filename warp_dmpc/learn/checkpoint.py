"""Trained-model checkpoints: a folder `NAME.ckpt/` that is data only, never code.

    NAME.ckpt/weights.pt   a flat {str: tensor} dict (torch.save), read with torch.load(weights_only=True)
    NAME.ckpt/meta.json    everything else, as JSON: schema, kind, robot, dataset hash, configs,
                           constants, package versions, training progress, a manifest of the tensors
                           and the SHA-256 of weights.pt

Checkpoints are shared like datasets, so loading one runs nothing from it: weights.pt goes through
torch's weights-only unpickler (a pickled object of any other class is refused before it is built)
and must hold tensors only; meta.json is plain JSON. A save writes a hidden sibling folder and
renames it into place, so a reader sees the old checkpoint or the new one, never half of one.

Reserved tensor keys: "__rng__/<name>" for torch generator states (uint8, `torch_rng_state`).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import pickle
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from warp_dmpc.core import atomic
from warp_dmpc.core.atomic import atomic_folder, one_line
from warp_dmpc.core.errors import DmpcError
from warp_dmpc.datasets.schema import canonical_json
from warp_dmpc.datasets.store import package_versions
from warp_dmpc.robots.model import FLANGE_SITE as DEFAULT_FLANGE  # what checkpoints before the flange was stored had

SCHEMA_NAME = "warp-dmpc/checkpoint"
SCHEMA_VERSION = 1
WEIGHTS, META = "weights.pt", "meta.json"
RNG_PREFIX = "__rng__/"
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "Philox", "SFC64", "MT19937")  # what a state may name


class CheckpointError(DmpcError):
    """A checkpoint that is missing, corrupt, unsafe, of another schema, robot or dataset."""


@dataclass
class Checkpoint:
    path: Path
    tensors: dict[str, torch.Tensor]
    meta: dict[str, Any]


def dataset_sha256(dataset) -> str:
    """The dataset's identity for a checkpoint: SHA-256 of the canonical JSON of its resolved
    config (attrs["config"], which holds the MJCF hash for generated sets), robot, MJCF hash,
    episode_ends and status. Cheap (no data is read) and stable across copies, zips and URLs;
    it changes when episodes are added, finished or fail."""
    a = dataset.attrs
    doc = {"config": a.get("config"), "robot": a.get("robot"), "mjcf_sha256": a.get("mjcf_sha256"),
           "episode_ends": [int(e) for e in dataset.episode_ends], "status": [int(s) for s in dataset.status]}
    return hashlib.sha256(canonical_json(doc).encode()).hexdigest()


# ---- RNG states as plain data -----------------------------------------------------------------


def numpy_rng_state(gen: np.random.Generator) -> dict:
    """A JSON-able state of a numpy Generator (its bit generator's state dict)."""
    return json.loads(json.dumps(gen.bit_generator.state, default=int))


def numpy_rng(state: dict) -> np.random.Generator:
    """The Generator of `numpy_rng_state`; only numpy's own bit generators are accepted."""
    name = state.get("bit_generator") if isinstance(state, dict) else None
    if name not in _BIT_GENERATORS:
        raise CheckpointError(f"rng state names bit generator {name!r}; expected one of {', '.join(_BIT_GENERATORS)}")
    bg = getattr(np.random, name)()
    try:
        bg.state = state
    except (TypeError, ValueError, KeyError) as e:
        raise CheckpointError(f"rng state for {name} is malformed: {one_line(e)}") from None
    return np.random.Generator(bg)


def torch_rng_state(gen: torch.Generator | None = None) -> torch.Tensor:
    """A torch generator's state (default: the global one) as a uint8 tensor, for weights.pt."""
    return (gen.get_state() if gen is not None else torch.get_rng_state()).clone()


# ---- save ---------------------------------------------------------------------------------------


def _check_tensors(tensors: dict, where: str) -> dict[str, torch.Tensor]:
    if not isinstance(tensors, dict):
        raise CheckpointError(f"{where}: {WEIGHTS} holds a {type(tensors).__name__}, not a dict of tensors")
    out = {}
    for k, v in tensors.items():
        if not isinstance(k, str):
            raise CheckpointError(f"{where}: {WEIGHTS} has a key {k!r} that is not a string")
        if not isinstance(v, torch.Tensor) or type(v) not in (torch.Tensor, torch.nn.Parameter) \
                or v.layout != torch.strided:
            raise CheckpointError(f"{where}: {WEIGHTS} entry {k!r} is a {type(v).__name__}, not a dense tensor")
        out[k] = v
    return out


def _manifest(tensors: dict[str, torch.Tensor]) -> dict:
    return {k: {"dtype": str(v.dtype).removeprefix("torch."), "shape": list(v.shape)} for k, v in tensors.items()}


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _is_complete(folder: Path) -> bool:
    return (folder / META).is_file() and (folder / WEIGHTS).is_file()


def recover(path: str | os.PathLike) -> None:
    """A save killed between its two renames leaves no `path` but the complete old checkpoint
    moved aside: put it back (a no-op while `path` exists). Readers and trainers call this first."""
    atomic.recover(Path(path).expanduser(), _is_complete)



def save_checkpoint(path: str | os.PathLike, tensors: dict[str, torch.Tensor], meta: dict) -> Path:
    """Write a checkpoint folder atomically and return its path.

    tensors: {str: tensor}, saved as compact CPU copies. meta: JSON-able plain data; this adds
    schema, schema_version, created (unless given), package_versions (unless given), the tensor
    manifest and weights_sha256. The folder is built as a hidden sibling and renamed into place;
    an existing checkpoint is moved aside first and removed only once the new one is in place
    (and put back if that rename fails), so a failed save leaves the previous checkpoint as it was."""
    path = Path(path).expanduser()
    where = str(path)
    tensors = {k: v.detach().cpu().clone().contiguous() for k, v in _check_tensors(tensors, where).items()}
    meta = dict(meta)
    meta.update(schema=SCHEMA_NAME, schema_version=SCHEMA_VERSION, tensors=_manifest(tensors))
    meta.setdefault("created", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    meta.setdefault("package_versions", package_versions())
    parent = path.absolute().parent
    if not parent.is_dir():
        raise CheckpointError(f"cannot save checkpoint {where}: folder {parent} does not exist")
    if path.exists() and not (path.is_dir() and ((path / META).is_file() or not any(path.iterdir()))):
        raise CheckpointError(f"cannot save checkpoint {where}: it exists and is not a checkpoint folder")
    recover(path)
    try:
        with atomic_folder(path, "saving", replace=True) as tmp:  # flushed to disk before the rename
            torch.save(tensors, tmp / WEIGHTS)
            meta["weights_sha256"] = _sha256_file(tmp / WEIGHTS)
            try:
                text = json.dumps(meta, indent=1, allow_nan=False)
            except (TypeError, ValueError) as e:
                raise CheckpointError(f"cannot save checkpoint {where}: meta is not JSON-able: "
                                      f"{one_line(e)}") from None
            (tmp / META).write_text(text + "\n", encoding="utf-8")
    except OSError as e:
        raise CheckpointError(f"cannot save checkpoint {where}: {one_line(e)}") from None
    return path


# ---- load ---------------------------------------------------------------------------------------


def read_meta(path: str | os.PathLike, expect_schema: int = SCHEMA_VERSION) -> dict:
    """meta.json of a checkpoint, with its schema checked (no tensor is read)."""
    path = Path(path).expanduser()
    where = str(path)
    recover(path)
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {where}: no such folder")
    if not path.is_dir():
        raise CheckpointError(f"{where} is not a checkpoint: a file, not a NAME.ckpt folder")
    if not (path / META).is_file():
        raise CheckpointError(f"{where} is not a checkpoint: {META} is missing")
    try:
        meta = json.loads((path / META).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise CheckpointError(f"{where}: {META} is corrupt: {one_line(e)}") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{where}: {META} is corrupt: a {type(meta).__name__}, not an object")
    if meta.get("schema") != SCHEMA_NAME:
        raise CheckpointError(f"{where}: schema {meta.get('schema')!r}, not {SCHEMA_NAME!r}")
    version = meta.get("schema_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise CheckpointError(f"{where}: schema_version {version!r} is not an integer")
    if version != expect_schema:
        raise CheckpointError(f"{where}: checkpoint schema version {version}; this warp-dmpc reads version "
                              f"{expect_schema}: retrain, or use the warp-dmpc that wrote it")
    return meta


def checkpoint_flange(path: str | os.PathLike | None) -> str | None:
    """The flange (site or body of the robot's MJCF) a checkpoint was trained for; None without a checkpoint."""
    if path is None:
        return None
    flange = read_meta(Path(path).expanduser(), SCHEMA_VERSION).get("flange", DEFAULT_FLANGE)
    if not isinstance(flange, str) or not flange:
        raise CheckpointError(f"{path}: its flange {flange!r} is not a name")
    return flange


def load_checkpoint(path: str | os.PathLike, expect_robot: str | None = None, expect_schema: int = SCHEMA_VERSION,
                    expect_kind: str | None = None, expect_flange: str | None = None) -> Checkpoint:
    """Read and check a checkpoint. Raises CheckpointError (one line, naming the path) for a
    missing folder, a missing or corrupt meta.json or weights.pt, another schema (version), kind
    or robot, weights that do not match meta.json's hash or manifest, non-finite values in a
    floating-point tensor, and anything in weights.pt that is not a tensor (refused by the
    weights-only unpickler before it is built)."""
    path = Path(path).expanduser()
    where = str(path)
    meta = read_meta(path, expect_schema)
    if expect_kind is not None and meta.get("kind") != expect_kind:
        raise CheckpointError(f"{where}: a {meta.get('kind')!r} checkpoint, expected {expect_kind!r}")
    if expect_robot is not None and meta.get("robot") != expect_robot:
        raise CheckpointError(f"{where}: a checkpoint of robot {meta.get('robot')!r}, not {expect_robot!r}")
    if expect_flange is not None and meta.get("flange", DEFAULT_FLANGE) != expect_flange:
        raise CheckpointError(f"{where}: trained for flange {meta.get('flange', DEFAULT_FLANGE)!r}, not {expect_flange!r} "
                              "(leave --flange out to use the checkpoint's)")
    weights = path / WEIGHTS
    if not weights.is_file():
        raise CheckpointError(f"{where}: {WEIGHTS} is missing")
    if meta.get("weights_sha256") != _sha256_file(weights):
        raise CheckpointError(f"{where}: {WEIGHTS} does not match the hash in {META} (corrupt or replaced)")
    try:
        tensors = torch.load(weights, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        found = re.search(r"GLOBAL (\S+)", str(e))
        what = f" ({found.group(1)})" if found else ""
        raise CheckpointError(f"{where}: {WEIGHTS} holds a pickled object that is not a tensor{what}; "
                              "refused, nothing in it was run") from None
    except Exception as e:  # a truncated or foreign file
        raise CheckpointError(f"{where}: {WEIGHTS} is corrupt: {one_line(e)}") from None
    tensors = _check_tensors(tensors, where)
    if _manifest(tensors) != meta.get("tensors"):
        raise CheckpointError(f"{where}: {WEIGHTS} does not hold the tensors {META} lists")
    for name, t in tensors.items():  # a network with NaN weights would fault at every control step
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise CheckpointError(f"{where}: tensor {name!r} has non-finite values ({int((~torch.isfinite(t)).sum())} "
                                  f"of {t.numel()}); refused")
    return Checkpoint(path, tensors, meta)


def check_dataset(meta: dict, dataset, where: str = "checkpoint") -> None:
    """Refuse a dataset of another robot, MJCF or content (hash) than the checkpoint's."""
    a = dataset.attrs
    if a.get("robot") != meta.get("robot"):
        raise CheckpointError(f"{where} is for robot {meta.get('robot')!r}; {dataset.url} is a dataset of "
                              f"{a.get('robot')!r}")
    sha = (meta.get("dataset") or {}).get("sha256")
    if sha is not None and sha != dataset_sha256(dataset):
        raise CheckpointError(f"{where} was trained on dataset {sha[:12]}, not on {dataset.url} "
                              f"({dataset_sha256(dataset)[:12]})")


__all__ = ["SCHEMA_NAME", "SCHEMA_VERSION", "Checkpoint", "CheckpointError", "check_dataset", "dataset_sha256",
           "load_checkpoint", "numpy_rng", "numpy_rng_state", "package_versions", "read_meta", "recover",
           "save_checkpoint", "torch_rng_state"]
