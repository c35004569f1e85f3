"""Writing, reading, validating and packing trajectory datasets (zarr v3 groups).

Layout (docs/dataset-format.md is the full description)::

    <root>/zarr.json            group; attributes: schema, schema_version, robot, mjcf, ...
    <root>/data/<field>         float32 [total_steps, *per_step], chunks (chunk_len, *per_step)
    <root>/meta/episode_ends    int64 [n_episodes], exclusive end of each episode on the time axis
    <root>/meta/episode_starts  int64 [n_episodes]
    <root>/meta/scenario        string [n_episodes]
    <root>/meta/seed            int64 [n_episodes]
    <root>/meta/status          int8 [n_episodes], chunk 1: 0 pending, 1 done, 2 failed
    <root>/meta/failure         string [n_episodes], chunk 1: message of a failed episode

Episode lengths are fixed at creation and every episode covers whole chunks, so each episode owns
its chunk files: writers in separate processes never touch the same file, and rewriting one
episode leaves every other episode's bytes alone. An episode's status chunk is written after its
data, so an episode cut off half-way stays pending and is redone on resume.

Reading is data only: the store is opened as zarr v3 (zarr v2 could name a pickle codec), and
every array's codecs and data type are checked against an allow-list before any chunk is read.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import re
import shutil
import stat
import uuid
import zipfile
from collections.abc import Iterator
from importlib import metadata as _metadata
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlparse

import numpy as np
import zarr
from zarr.storage import LocalStore, ZipStore

from warp_dmpc.core.atomic import atomic_folder, one_line
from warp_dmpc.core.config import ConfigError
from warp_dmpc.datasets.schema import (
    DONE,
    FAILED,
    KNOWN_SCHEMA_VERSIONS,
    PENDING,
    RECORDED_PACKAGES,
    REQUIRED_ATTRS,
    REQUIRED_USER_ATTRS,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    STATUS_NAMES,
    DatasetError,
    DatasetExistsError,
    check_field_shapes,
    choose_chunk_len,
    config_sha256,
    field_attrs,
    mjcf_sha256,
)

# Codecs a dataset may use. Anything else (a plugin codec, numcodecs.* wrappers) is refused before
# a chunk is decoded: a dataset from someone else's URL is data, never code.
_ALLOWED_CODECS = frozenset(
    {"bytes", "blosc", "zstd", "gzip", "crc32c", "transpose", "vlen-utf8", "sharding_indexed"}
)
# numpy dtype kinds a dataset may hold: bool, integers, floats, and zarr's variable-length string.
_ALLOWED_KINDS = frozenset("biufT")
_META_ARRAYS = ("episode_ends", "scenario", "seed", "status")
_FAILURE_MAX_CHARS = 2000


def _compressor() -> zarr.codecs.BloscCodec:
    # zstd with byte shuffle: float32 trajectories compress well and decode fast.
    return zarr.codecs.BloscCodec(cname="zstd", clevel=5, shuffle="shuffle")


def package_versions() -> dict[str, str | None]:
    """The installed versions of the packages a dataset or checkpoint records (None: absent)."""
    out: dict[str, str | None] = {}
    for name in RECORDED_PACKAGES:
        try:
            out[name] = _metadata.version(name)
        except _metadata.PackageNotFoundError:
            out[name] = None
    return out


# --------------------------------------------------------------------------------------------
# Safety checks on what a store holds
# --------------------------------------------------------------------------------------------


def _codec_names(codecs: Any) -> Iterator[str]:
    """Every codec name in a v3 codec list, including those nested in a sharding codec."""
    for c in codecs or ():
        if isinstance(c, dict):
            yield str(c.get("name"))
            conf = c.get("configuration") or {}
            if isinstance(conf, dict):
                yield from _codec_names(conf.get("codecs"))
                yield from _codec_names(conf.get("index_codecs"))


def _safe_array(group: zarr.Group, key: str, where: str) -> zarr.Array | None:
    """The array at `key` of `group`, or None if absent; refuses unknown codecs and dtypes."""
    try:
        node = group[key]
    except KeyError:
        return None
    except Exception as e:  # a malformed zarr.json and the like
        raise DatasetError(f"{where}: {key} cannot be read: {one_line(e)}") from None
    if not isinstance(node, zarr.Array):
        raise DatasetError(f"{where}: {key} is a group, expected an array")
    bad = sorted(set(_codec_names(node.metadata.to_dict().get("codecs"))) - _ALLOWED_CODECS)
    if bad:
        raise DatasetError(f"{where}: {key} uses codec(s) {', '.join(bad)} that this reader "
                           "refuses (data-only codecs are allowed)")  # fmt: skip
    if node.dtype.kind not in _ALLOWED_KINDS:
        raise DatasetError(f"{where}: {key} has data type {node.dtype}, which is not allowed")
    return node


def _check_zip_entries(zf: zipfile.ZipFile, where: str) -> None:
    """Refuse a zip whose entries could land outside a target folder ("zip slip"), are links, or
    are ambiguous (two entries with one name)."""
    seen: set[str] = set()
    for info in zf.infolist():
        name = info.filename
        norm = name.replace("\\", "/")
        if "\x00" in name:
            raise DatasetError(f"{where}: zip entry {name!r} has a NUL character; refused")
        if norm.startswith("/") or re.match(r"^[A-Za-z]:", norm):
            raise DatasetError(f"{where}: zip entry {name!r} is an absolute path; refused")
        if ".." in norm.split("/"):
            raise DatasetError(f"{where}: zip entry {name!r} leaves the target folder; refused")
        if stat.S_ISLNK(info.external_attr >> 16):
            raise DatasetError(f"{where}: zip entry {name!r} is a symbolic link; refused")
        if norm in seen:
            raise DatasetError(f"{where}: zip entry {name!r} appears twice; refused")
        if norm.rsplit("/", 1)[-1] == "zarr.json" and info.file_size > MAX_METADATA_BYTES:
            raise DatasetError(f"{where}: zip entry {name!r} holds {info.file_size:,} bytes of metadata, more than "
                               f"{MAX_METADATA_BYTES:,}; refused")
        seen.add(norm)


MAX_METADATA_BYTES = 64 << 20  # a zarr.json this large is no dataset's (theirs: the MJCF and config, ~0.1 MB)
HTTP_TIMEOUTS = {"sock_connect": 10.0, "sock_read": 30.0}  # s: a server that stops answering is an error in
# half a minute (aiohttp's default waits 300 s)


def _check_folder_entries(root: Path, where: str) -> None:
    """Refuse a dataset folder holding a symbolic link or anything but folders and plain files (a
    chunk linked to /dev/zero is read until memory runs out), and metadata past MAX_METADATA_BYTES."""
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            entry = Path(folder) / name
            st = entry.lstat()
            if stat.S_ISLNK(st.st_mode):
                raise DatasetError(f"{where}: {entry.relative_to(root)} is a symbolic link; refused")
            if not (stat.S_ISDIR(st.st_mode) or stat.S_ISREG(st.st_mode)):
                raise DatasetError(f"{where}: {entry.relative_to(root)} is not a plain file; refused")
            if name == "zarr.json" and st.st_size > MAX_METADATA_BYTES:
                raise DatasetError(f"{where}: {entry.relative_to(root)} holds {st.st_size:,} bytes of "
                                   f"metadata, more than {MAX_METADATA_BYTES:,}; refused")


def _http_options(url: str, storage_options: dict | None, chained: bool = False) -> dict | None:
    """fsspec's options for an http(s) URL with read timeouts (HTTP_TIMEOUTS) unless given; `chained`:
    the URL is read through another filesystem (zip::), which takes them under the protocol's name."""
    protocol = url.split("://", 1)[0]
    if protocol not in ("http", "https"):
        return storage_options
    options = dict(storage_options or {})
    layer = dict(options.get(protocol) or {}) if chained else options
    client = dict(layer.get("client_kwargs") or {})
    if "timeout" not in client:
        import aiohttp

        client["timeout"] = aiohttp.ClientTimeout(**HTTP_TIMEOUTS)
    layer["client_kwargs"] = client
    if chained:
        options[protocol] = layer
    return options


# --------------------------------------------------------------------------------------------
# Opening stores
# --------------------------------------------------------------------------------------------


def _local_path(url: str | os.PathLike) -> Path | None:
    """The local path of `url` if it is a path or a file:// URL, else None."""
    if isinstance(url, os.PathLike):
        return Path(url).expanduser()
    text = str(url)
    if text.startswith("file://"):
        return Path(unquote(urlparse(text).path))
    if "://" in text or "::" in text:
        return None
    return Path(text).expanduser()


def _open_store(url: str | os.PathLike, storage_options: dict | None) -> tuple[Any, str]:
    """A read-only zarr store for a folder, a .zarr.zip, or an fsspec URL, and a short name."""
    path = _local_path(url)
    if path is not None:
        where = str(path)
        if not path.exists():
            raise DatasetError(f"no dataset at {where}: no such file or folder")
        if path.is_dir():
            _check_folder_entries(path, where)
            return LocalStore(path, read_only=True), where
        if not zipfile.is_zipfile(path):
            raise DatasetError(f"{where} is not a warp-dmpc dataset: a file that is not a zip")
        try:
            with zipfile.ZipFile(path) as zf:
                _check_zip_entries(zf, where)
        except (zipfile.BadZipFile, OSError) as e:
            raise DatasetError(f"{where}: cannot read the zip: {one_line(e)}") from None
        return ZipStore(path, mode="r"), where

    from zarr.storage import FsspecStore

    text = str(url)
    where = text
    try:
        if text.split("?")[0].rstrip("/").endswith(".zip") and "::" not in text:
            # A remote zip: fsspec's zip filesystem over the remote file, names checked first.
            store = FsspecStore.from_url(f"zip::{text}", storage_options=_http_options(text, storage_options, True),
                                         read_only=True)  # fmt: skip
            zf = getattr(getattr(store.fs, "sync_fs", store.fs), "zip", None)
            if isinstance(zf, zipfile.ZipFile):
                _check_zip_entries(zf, where)
            return store, where
        return FsspecStore.from_url(text, storage_options=_http_options(text, storage_options), read_only=True), where
    except DatasetError:
        raise
    except ImportError as e:
        raise DatasetError(f"cannot read {where}: {one_line(e)}") from None
    except Exception as e:
        raise DatasetError(f"cannot open {where}: {one_line(e)}") from None


def _open_group(store: Any, where: str, mode: str) -> zarr.Group:
    """The dataset's root group, with its schema name and version checked."""
    try:
        # zarr_format=3 always: a zarr v2 store could name an object codec that unpickles.
        group = zarr.open_group(store, mode=mode, zarr_format=3)
    except Exception as e:
        reason = one_line(e)
        if isinstance(e, (FileNotFoundError, KeyError)) or "not found" in reason.lower():
            reason = "no zarr v3 group there"
        raise DatasetError(f"{where} is not a warp-dmpc dataset: {reason}") from None
    attrs = group.attrs
    schema = attrs.get("schema")
    if schema is None:
        raise DatasetError(f"{where} is a zarr group but not a warp-dmpc dataset "
                           "(no 'schema' attribute)")  # fmt: skip
    if schema != SCHEMA_NAME:
        raise DatasetError(f"{where} has schema {schema!r}, not {SCHEMA_NAME!r}")
    version = attrs.get("schema_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise DatasetError(f"{where}: schema_version {version!r} is not an integer")
    if version > SCHEMA_VERSION:
        raise DatasetError(f"{where} has schema version {version}; this warp-dmpc reads up to "
                           f"{SCHEMA_VERSION}: upgrade warp-dmpc")  # fmt: skip
    return group


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------


def _is_dataset_dir(path: Path) -> bool:
    """Whether `path` is a folder holding a warp-dmpc dataset (read straight from zarr.json)."""
    try:
        meta = json.loads((path / "zarr.json").read_text(encoding="utf-8"))
        return meta.get("attributes", {}).get("schema") == SCHEMA_NAME
    except (OSError, ValueError, AttributeError):
        return False


def check_dataset_robot(dataset: TrajectoryDataset, robot: Any) -> None:
    """What every command that learns from a dataset checks before any work: the checks of
    `dmpc dataset validate` (on the done episodes), then that it is of `robot` (a RobotModel: its
    name, joint count and MJCF hash), so a dataset validate rejects is refused by all of them."""
    problems = dataset.validate(incomplete_ok=True)
    if problems:
        more = f" (and {len(problems) - 1} more: dmpc dataset validate lists them)" if len(problems) > 1 else ""
        raise DatasetError(f"{dataset.url}: not a valid dataset: {problems[0]}{more}")
    a = dataset.attrs
    if a.get("robot") != robot.name:
        raise ConfigError(f"{dataset.url}: a dataset of robot {a.get('robot')!r}, not {robot.name!r}")
    if dataset.fields.get("q") != (robot.n,):
        raise ConfigError(f"{dataset.url}: its q has shape {list(dataset.fields.get('q', ()))} per step, "
                           f"{robot.name!r} has {robot.n} joints")
    sha = (a.get("config") or {}).get("mjcf_sha256") if isinstance(a.get("config"), dict) else None
    if sha is not None and sha != robot.mjcf_sha256:
        raise ConfigError(f"{dataset.url}: made with another MJCF of {robot.name!r} ({sha[:12]}, this model "
                           f"{robot.mjcf_sha256[:12]}): its tau_mismatch is relative to that model")


def check_replaceable(path: str | os.PathLike, overwrite: bool) -> bool:
    """Whether a new dataset at `path` replaces something there (an empty folder, or with
    `overwrite` a warp-dmpc dataset). Raises DatasetExistsError for anything else: an existing
    dataset without `overwrite`, or a file or folder that is not a warp-dmpc dataset."""
    path = Path(path)
    if not (path.exists() or path.is_symlink()):
        return False
    if path.is_dir() and not any(path.iterdir()):
        return True
    if not path.is_dir() or not _is_dataset_dir(path):
        raise DatasetExistsError(f"{path} already exists and is not a warp-dmpc dataset; refusing to replace it")
    if not overwrite:
        raise DatasetExistsError(f"{path} already exists; resume it or overwrite it")
    return True


class DatasetWriter:
    """Writes the episodes of one dataset folder, possibly from several processes at once.

    Made by `create` (a new dataset, every episode pending) or `open_for_resume` (an existing one
    made with the same config). A writer can be pickled into a spawned worker: it holds only the
    path and the layout and reopens the store there. Each `write_episode` touches only that
    episode's chunk files and its status chunk.
    """

    def __init__(self, path: Path, group: zarr.Group):
        self.path = Path(path)
        self._group: zarr.Group | None = group
        self._load_layout(group)

    def _load_layout(self, group: zarr.Group) -> None:
        attrs = group.attrs
        self.attrs: dict[str, Any] = dict(attrs)
        self.chunk_len = int(attrs["chunk_len"])
        self.fields: dict[str, tuple[int, ...]] = {
            name: tuple(int(s) for s in spec["shape"]) for name, spec in attrs["fields"].items()
        }
        where = str(self.path)
        ends = _safe_array(group, "meta/episode_ends", where)
        if ends is None:
            raise DatasetError(f"{where}: meta/episode_ends is missing")
        self.episode_ends = np.asarray(ends[:], dtype=np.int64)
        self.episode_starts = np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)
        self.n_episodes = len(self.episode_ends)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_group"] = None  # zarr handles do not cross processes; reopen there
        return state

    def _g(self) -> zarr.Group:
        if self._group is None:
            self._group = zarr.open_group(LocalStore(self.path), mode="r+", zarr_format=3)
        return self._group

    # -- making and opening ---------------------------------------------------------------

    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        *,
        attrs: dict[str, Any],
        fields: dict[str, tuple[int, ...]],
        episode_lengths: list[int],
        scenarios: list[str],
        seeds: list[int],
        overwrite: bool = False,
    ) -> DatasetWriter:
        """Create a dataset folder with every episode pending.

        attrs: root attributes; must hold robot, mjcf (XML text), dt_sim, dt_ctrl and config (the
            resolved config, JSON-able). The writer adds schema, schema_version, mjcf_sha256,
            config_sha256, chunk_len, fields, package_versions (unless given) and created. An
            optional attrs["fields"] = {name: {"unit": ..., "description": ...}} overrides units.
        fields: {name: per-step shape}, e.g. {"t": (), "q": (n,), "wrench": (L, 6)}; must include
            t, q, qd, tau, tau_mismatch.
        episode_lengths, scenarios, seeds: one entry per episode, in time-axis order.
        overwrite: replace an existing dataset at `path`. The new skeleton is built in a hidden
            sibling folder first and swapped in by renames, so a failure while creating leaves
            the old dataset as it was. A folder that is not a warp-dmpc dataset (and not empty)
            is never replaced, overwrite or not.

        Raises DatasetExistsError for an existing non-empty path (without overwrite) and
        DatasetError for bad arguments or an OS failure (read-only target, missing parent,
        full disk), with the reason on one line.
        """
        path = Path(path).expanduser()
        if path.name.endswith(".zip"):
            raise DatasetError(f"{path}: write a dataset folder, then pack it to a .zip")
        lengths = [int(n) for n in episode_lengths]
        n = len(lengths)
        if len(scenarios) != n or len(seeds) != n:
            raise DatasetError(f"{n} episode lengths but {len(scenarios)} scenarios and "
                               f"{len(seeds)} seeds")  # fmt: skip
        chunk_len = choose_chunk_len(lengths)
        fields = {str(k): tuple(int(s) for s in v) for k, v in fields.items()}
        problems = check_field_shapes(fields)
        if problems:
            raise DatasetError(f"fields: {problems[0]}")
        missing = [k for k in REQUIRED_USER_ATTRS if k not in attrs]
        if missing:
            raise DatasetError(f"attrs missing: {', '.join(missing)}")
        if not isinstance(attrs["mjcf"], str):
            raise DatasetError("attrs['mjcf'] must be the MJCF XML text")
        root_attrs = {k: v for k, v in attrs.items() if k != "fields"}
        root_attrs.update(
            schema=SCHEMA_NAME,
            schema_version=SCHEMA_VERSION,
            mjcf_sha256=mjcf_sha256(attrs["mjcf"]),
            config_sha256=config_sha256(attrs["config"]),
            chunk_len=chunk_len,
            fields=field_attrs(fields, attrs.get("fields")),
            package_versions=attrs.get("package_versions") or package_versions(),
            created=attrs.get("created")
            or _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        )
        try:
            json.dumps(root_attrs, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise DatasetError(f"attrs are not JSON-able: {e}") from None

        replace_existing = check_replaceable(path, overwrite)  # refuse before building anything
        parent = path.absolute().parent
        if not parent.is_dir():
            raise DatasetError(f"cannot create dataset {path}: folder {parent} does not exist")

        try:  # removes the .creating folders of killed creates; a failure leaves `path` as it was
            with atomic_folder(path, "creating", replace=replace_existing) as tmp:
                _build_skeleton(tmp, root_attrs, fields, lengths, chunk_len, scenarios, seeds)
        except OSError as e:
            raise DatasetError(f"cannot create dataset {path}: {one_line(e)}") from None
        return cls(path, zarr.open_group(LocalStore(path), mode="r+", zarr_format=3))

    @classmethod
    def open_for_resume(cls, path: str | os.PathLike, *, config_sha256: str) -> DatasetWriter:
        """Open an existing dataset folder to write its pending episodes.

        Refuses (DatasetError, one line) a path that is not a dataset folder, and a dataset made
        from a config whose hash is not `config_sha256`.
        """
        path = Path(path).expanduser()
        where = str(path)
        if not path.is_dir():
            if path.exists():
                raise DatasetError(f"cannot resume {where}: not a dataset folder")
            raise DatasetError(f"cannot resume {where}: no such folder")
        try:
            store = LocalStore(path)
        except OSError as e:
            raise DatasetError(f"cannot resume {where}: {one_line(e)}") from None
        group = _open_group(store, where, mode="r+")
        stored = group.attrs.get("config_sha256")
        if stored != config_sha256:
            raise DatasetError(f"cannot resume {where}: it was made with config {stored}, "
                               f"not this config {config_sha256}")  # fmt: skip
        return cls(path, group)

    # -- writing ----------------------------------------------------------------------------

    def status(self) -> np.ndarray:
        """int8 [n_episodes]: 0 pending, 1 done, 2 failed (read fresh from the store)."""
        return np.asarray(self._g()["meta/status"][:], dtype=np.int8)

    def pending_episodes(self, *, include_failed: bool = True) -> list[int]:
        """Indices of the episodes still to write: pending ones, and failed ones unless
        include_failed=False."""
        s = self.status()
        todo = s != DONE if include_failed else s == PENDING
        return [int(i) for i in np.nonzero(todo)[0]]

    def _check_index(self, index: int) -> int:
        i = int(index)
        if not 0 <= i < self.n_episodes:
            raise DatasetError(f"episode {index} out of range: the dataset has "
                               f"{self.n_episodes} episodes")  # fmt: skip
        return i

    def write_episode(self, index: int, arrays: dict[str, np.ndarray]) -> None:
        """Write episode `index` and mark it done.

        arrays: {field: array [len_e, *per_step]} for every field of the dataset, finite, any
            real dtype (stored as float32).

        Everything is checked before anything is written. The status is set to pending first
        (for a rewrite), then the data slices are written (whole chunks this episode owns), then
        the status becomes done: an interruption at any point leaves the episode pending.
        """
        i = self._check_index(index)
        start, end = int(self.episode_starts[i]), int(self.episode_ends[i])
        missing = [f for f in self.fields if f not in arrays]
        extra = [f for f in arrays if f not in self.fields]
        if missing or extra:
            parts = ([f"missing {', '.join(missing)}"] if missing else []) + (
                [f"unknown {', '.join(extra)}"] if extra else []
            )
            raise DatasetError(f"episode {i}: fields {'; '.join(parts)}")
        ready: dict[str, np.ndarray] = {}
        for name, shape in self.fields.items():
            a = np.asarray(arrays[name])
            want = (end - start, *shape)
            if a.shape != want:
                raise DatasetError(f"episode {i}: field {name} has shape {a.shape}, "
                                   f"expected {want}")  # fmt: skip
            if a.dtype.kind not in "biuf":
                raise DatasetError(f"episode {i}: field {name} has dtype {a.dtype}, not real")
            with np.errstate(over="ignore"):  # too large for float32 becomes inf, refused below
                a32 = np.ascontiguousarray(a, dtype=np.float32)
            finite = np.isfinite(a32)
            if not finite.all():
                step = int(np.argwhere(~finite)[0][0])
                raise DatasetError(f"episode {i}: field {name} is not finite (in float32) at "
                                   f"step {step}")  # fmt: skip
            ready[name] = a32
        g = self._g()
        status = g["meta/status"]
        try:
            before = int(status[i])
            if before != PENDING:
                status[i] = PENDING
            data = g["data"]
            for name, a32 in ready.items():
                data[name][start:end] = a32
            if before == FAILED:
                g["meta/failure"][i] = ""
            status[i] = DONE
        except OSError as e:
            raise DatasetError(f"cannot write episode {i} to {self.path}: {one_line(e)}") from None

    def failure(self, index: int) -> str:
        """The message a failed episode was marked with ("" for the others)."""
        return str(self._g()["meta/failure"][self._check_index(index)])

    def mark_failed(self, index: int, message: str) -> None:
        """Mark episode `index` failed with a one-line message (kept in meta/failure)."""
        i = self._check_index(index)
        text = " ".join(str(message).split())[:_FAILURE_MAX_CHARS]
        g = self._g()
        try:
            g["meta/failure"][i] = text
            g["meta/status"][i] = FAILED
        except OSError as e:
            raise DatasetError(f"cannot mark episode {i} failed in {self.path}: "
                               f"{one_line(e)}") from None  # fmt: skip


def _build_skeleton(root: Path, attrs: dict, fields: dict[str, tuple[int, ...]],
                    lengths: list[int], chunk_len: int, scenarios: list[str],
                    seeds: list[int]) -> None:  # fmt: skip
    """Write the group, its empty data arrays and the episode metadata into a new empty folder."""
    n = len(lengths)
    ends = np.cumsum(np.asarray(lengths, dtype=np.int64))
    total = int(ends[-1])
    group = zarr.open_group(LocalStore(root), mode="w-", zarr_format=3, attributes=attrs)
    data = group.create_group("data")
    for name, shape in fields.items():
        spec = attrs["fields"][name]
        # NaN fill: a chunk that was never written reads as non-finite, which validate reports.
        data.create_array(
            name,
            shape=(total, *shape),
            dtype="float32",
            chunks=(chunk_len, *(max(int(s), 1) for s in shape)),
            compressors=_compressor(),
            fill_value=np.nan,
            attributes={"unit": spec["unit"], "description": spec["description"]},
        )
    meta = group.create_group("meta")
    meta.create_array("episode_ends", shape=(n,), dtype="int64", chunks=(n,))[:] = ends
    meta.create_array("episode_starts", shape=(n,), dtype="int64", chunks=(n,))[:] = ends - lengths
    meta.create_array("seed", shape=(n,), dtype="int64", chunks=(n,))[:] = np.asarray(
        [int(s) for s in seeds], dtype=np.int64
    )
    meta.create_array("scenario", shape=(n,), dtype=str, chunks=(n,))[:] = np.asarray(
        [str(s) for s in scenarios], dtype=object
    )
    # Chunk 1: each episode's writer owns its status and failure chunks.
    meta.create_array("status", shape=(n,), dtype="int8", chunks=(1,), fill_value=PENDING,
                      compressors=None)  # fmt: skip
    meta.create_array("failure", shape=(n,), dtype=str, chunks=(1,), fill_value="")


# --------------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------------


def open_dataset(url: str | os.PathLike, *, storage_options: dict | None = None) -> TrajectoryDataset:
    """Open a dataset for reading: a folder, a .zarr.zip file, or an fsspec URL.

    url: a path, file://..., http(s)://... (fsspec + aiohttp), s3://... (needs s3fs), or a
        remote .zip URL. storage_options go to fsspec (e.g. {"anon": True} for s3).

    Only data is read: no pickle, no code. Raises DatasetError (one line) for a missing path,
    something that is not a dataset, another schema, or a newer schema version.
    """
    store, where = _open_store(url, storage_options)
    try:
        group = _open_group(store, where, mode="r")
        return TrajectoryDataset(group, store, where)
    except BaseException:
        try:
            store.close()
        except Exception:
            pass
        raise


class CheckedArray:
    """A read-only zarr array whose reads fail as one DatasetError line: a chunk that does not
    decode (corrupt, truncated, or not what its metadata says) is the data's fault, not a crash."""

    def __init__(self, array: zarr.Array, where: str):
        self._array, self._where = array, where

    def __getattr__(self, name: str) -> Any:
        return getattr(self._array, name)

    def __getitem__(self, key: Any) -> np.ndarray:
        try:
            return self._array[key]
        except Exception as e:  # blosc's RuntimeError, a short chunk's ValueError, a remote read's errors
            raise DatasetError(f"{self._where}: a chunk cannot be read (corrupt or truncated?): {one_line(e)}") from None


class TrajectoryDataset:
    """A trajectory dataset opened for reading.

    attrs: the root attributes. n_episodes, episode_ends / episode_starts (int64 [n_episodes]),
    scenarios (list of str), seeds (int64 [n_episodes]), status (int8 [n_episodes]), fields
    ({name: per-step shape}), chunk_len, total_steps. Use as a context manager (or call close())
    to release a zip file.
    """

    def __init__(self, group: zarr.Group, store: Any, where: str):
        self._group = group
        self._store = store
        self.url = where
        self.attrs: dict[str, Any] = dict(group.attrs)
        fields = self.attrs.get("fields")
        if not isinstance(fields, dict):
            raise DatasetError(f"{where}: the 'fields' attribute is missing or not a mapping")
        try:
            self.fields: dict[str, tuple[int, ...]] = {
                str(k): tuple(int(s) for s in v["shape"]) for k, v in fields.items()
            }
        except (TypeError, KeyError, ValueError):
            raise DatasetError(f"{where}: the 'fields' attribute is malformed") from None
        self.chunk_len = self.attrs.get("chunk_len")
        meta: dict[str, np.ndarray] = {}
        for key in _META_ARRAYS:
            arr = _safe_array(group, f"meta/{key}", where)
            if arr is None:
                raise DatasetError(f"{where}: meta/{key} is missing")
            meta[key] = arr[:]
        self.episode_ends = np.asarray(meta["episode_ends"]).astype(np.int64)
        self.n_episodes = len(self.episode_ends)
        self.episode_starts = np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)
        self.scenarios: list[str] = [str(s) for s in meta["scenario"]]
        self.seeds = np.asarray(meta["seed"]).astype(np.int64)
        self.status = np.asarray(meta["status"]).astype(np.int8)
        self.total_steps = int(self.episode_ends[-1]) if self.n_episodes else 0
        self._arrays: dict[str, zarr.Array] = {}

    # -- plumbing ---------------------------------------------------------------------------

    def close(self) -> None:
        """Release the store (closes a zip file)."""
        try:
            self._store.close()
        except Exception:
            pass

    def __enter__(self) -> TrajectoryDataset:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return (f"TrajectoryDataset({self.url!r}, robot={self.attrs.get('robot')!r}, "
                f"episodes={self.n_episodes}, steps={self.total_steps})")  # fmt: skip

    def array(self, name: str) -> CheckedArray:
        """The zarr array data/<name> (codecs and dtype checked), whose reads of a corrupt or
        truncated chunk raise DatasetError."""
        if name not in self._arrays:
            arr = _safe_array(self._group, f"data/{name}", self.url)
            if arr is None:
                raise DatasetError(f"{self.url}: field {name!r} is not in the dataset")
            self._arrays[name] = CheckedArray(arr, f"{self.url}: data/{name}")
        return self._arrays[name]

    def _check_index(self, index: int) -> int:
        i = int(index)
        if not 0 <= i < self.n_episodes:
            raise DatasetError(f"episode {index} out of range: {self.url} has "
                               f"{self.n_episodes} episodes")  # fmt: skip
        return i

    # -- episodes ---------------------------------------------------------------------------

    def episode(self, index: int, fields: list[str] | None = None, *,
                allow_incomplete: bool = False) -> dict[str, np.ndarray]:  # fmt: skip
        """{field: float32 [len_e, *per_step]} of episode `index` (all fields unless `fields`).

        Refuses an episode that is not done unless allow_incomplete (then pending parts read
        as NaN, the fill value)."""
        i = self._check_index(index)
        if self.status[i] != DONE and not allow_incomplete:
            raise DatasetError(f"episode {i} of {self.url} is "
                               f"{STATUS_NAMES.get(int(self.status[i]), 'unknown')}, not done")  # fmt: skip
        start, end = int(self.episode_starts[i]), int(self.episode_ends[i])
        names = list(self.fields) if fields is None else list(fields)
        return {name: np.asarray(self.array(name)[start:end]) for name in names}

    def episodes(self, scenario: str | None = None,
                 fields: list[str] | None = None) -> Iterator[tuple[int, dict[str, np.ndarray]]]:  # fmt: skip
        """Yield (index, episode(index)) for every done episode, of one scenario if given."""
        for i in range(self.n_episodes):
            if self.status[i] == DONE and (scenario is None or self.scenarios[i] == scenario):
                yield i, self.episode(i, fields)

    def done_episodes(self, scenario: str | None = None) -> list[int]:
        """Indices of the done episodes, of one scenario if given."""
        return [i for i in range(self.n_episodes) if self.status[i] == DONE
                and (scenario is None or self.scenarios[i] == scenario)]  # fmt: skip

    def transitions(self, episodes: list[int] | None = None):
        """A torch Dataset of (x, u, x_next, disturbance) float32 tensors, held in memory.

        x = concat(q, qd)[k] [2n], u = tau[k] [n] (commanded), x_next = concat(q, qd)[k + 1] [2n],
        disturbance = tau_mismatch[k] [n], for k = 0 .. len_e - 2 of each episode: a transition
        never crosses an episode boundary. episodes: indices (default every done episode); each
        must be done.
        """
        from warp_dmpc.datasets.transitions import TransitionDataset

        idx = self.done_episodes() if episodes is None else [self._check_index(i) for i in episodes]
        not_done = [i for i in idx if self.status[i] != DONE]
        if not_done:
            raise DatasetError(f"episodes {not_done[:10]} of {self.url} are not done")
        parts: dict[str, list[np.ndarray]] = {"x": [], "u": [], "x_next": [], "d": [], "ep": []}
        for i in idx:
            e = self.episode(i, ["q", "qd", "tau", "tau_mismatch"])
            if len(e["q"]) < 2:
                continue
            x = np.concatenate([e["q"], e["qd"]], axis=1)
            parts["x"].append(x[:-1])
            parts["x_next"].append(x[1:])
            parts["u"].append(e["tau"][:-1])
            parts["d"].append(e["tau_mismatch"][:-1])
            parts["ep"].append(np.full(len(x) - 1, i, dtype=np.int64))
        n = self.fields["q"][0]
        widths = {"x": 2 * n, "x_next": 2 * n, "u": n, "d": n}

        def cat(key: str) -> np.ndarray:
            if parts[key]:
                return np.concatenate(parts[key])
            return np.zeros((0, widths[key]), np.float32) if key in widths else np.zeros(0, np.int64)

        return TransitionDataset(cat("x"), cat("u"), cat("x_next"), cat("d"), cat("ep"))

    # -- reports ----------------------------------------------------------------------------

    def _bytes_stored(self) -> int | None:
        path = _local_path(self.url)
        if path is not None and path.is_file():
            return path.stat().st_size
        if path is not None and path.is_dir():
            return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
        if str(self.url).startswith(("http://", "https://")):
            return None  # HTTP cannot list a folder reliably (and HEAD per chunk is slow)
        try:  # other remote stores (s3, ...) can list
            total = 0
            for name in self.fields:
                total += int(self.array(name).nbytes_stored())
            return total
        except Exception:
            return None

    def info(self) -> dict[str, Any]:
        """A summary: schema, robot, time steps, episodes per scenario and their status, steps,
        transitions, and sizes (bytes_stored is None where the store cannot list)."""
        per: dict[str, dict[str, int]] = {}
        lengths = self.episode_ends - self.episode_starts
        for i, name in enumerate(self.scenarios):
            d = per.setdefault(name, {"episodes": 0, "done": 0, "pending": 0, "failed": 0,
                                      "steps": 0})  # fmt: skip
            d["episodes"] += 1
            d[STATUS_NAMES.get(int(self.status[i]), "pending")] += 1
            d["steps"] += int(lengths[i]) if i < len(lengths) else 0
        uncompressed = 0
        for name in self.fields:
            try:
                uncompressed += int(self.array(name).nbytes)
            except DatasetError:
                pass
        counts = {v: int(np.sum(self.status == k)) for k, v in STATUS_NAMES.items()}
        return {
            "url": self.url,
            "schema": self.attrs.get("schema"),
            "schema_version": self.attrs.get("schema_version"),
            "robot": self.attrs.get("robot"),
            "dt_sim": self.attrs.get("dt_sim"),
            "dt_ctrl": self.attrs.get("dt_ctrl"),
            "created": self.attrs.get("created"),
            "chunk_len": self.chunk_len,
            "episodes": self.n_episodes,
            "status": counts,
            "scenarios": per,
            "steps": self.total_steps,
            "transitions": int(sum(max(int(lengths[i]) - 1, 0) for i in self.done_episodes())),
            "fields": {k: list(v) for k, v in self.fields.items()},
            "bytes_stored": self._bytes_stored(),
            "bytes_uncompressed": uncompressed,
            "package_versions": self.attrs.get("package_versions"),
        }

    def validate(self, incomplete_ok: bool = False) -> list[str]:
        """Every problem found, one line each; an empty list means valid.

        Checks: schema name and a known version; required attributes and fields; each field's
        shape [total_steps, *per_step] and dtype; episode_ends strictly increasing, on chunk
        boundaries and ending at total_steps; metadata lengths agree; every episode done (unless
        `incomplete_ok`: what reads only the done episodes, such as training); all data finite
        in done episodes (read chunk by chunk; a chunk never written reads as NaN); the MJCF and
        config hashes.
        """
        p: list[str] = []
        a = self.attrs
        if a.get("schema") != SCHEMA_NAME:
            p.append(f"schema is {a.get('schema')!r}, expected {SCHEMA_NAME!r}")
        if a.get("schema_version") not in KNOWN_SCHEMA_VERSIONS:
            p.append(f"schema_version {a.get('schema_version')!r} is not a known version "
                     f"({', '.join(map(str, sorted(KNOWN_SCHEMA_VERSIONS)))})")  # fmt: skip
        missing_attrs = [k for k in REQUIRED_ATTRS if k not in a]
        if missing_attrs:
            p.append(f"attributes missing: {', '.join(missing_attrs)}")
        mjcf = a.get("mjcf")
        if isinstance(mjcf, str) and a.get("mjcf_sha256") != mjcf_sha256(mjcf):
            p.append(f"mjcf_sha256 {a.get('mjcf_sha256')} does not match the MJCF text "
                     f"({mjcf_sha256(mjcf)})")  # fmt: skip
        if "config" in a:
            try:
                h = config_sha256(a["config"])
                if a.get("config_sha256") != h:
                    p.append(f"config_sha256 {a.get('config_sha256')} does not match the config "
                             f"({h})")  # fmt: skip
            except DatasetError as e:
                p.append(str(e))
        p += [f"fields: {m}" for m in check_field_shapes(self.fields)]

        # Episode metadata.
        ends = self.episode_ends
        n = self.n_episodes
        if n == 0:
            p.append("meta/episode_ends is empty")
        if n and (ends[0] <= 0 or np.any(np.diff(ends) <= 0)):
            p.append("meta/episode_ends is not strictly increasing from a positive first end")
        for key, arr in (("scenario", self.scenarios), ("seed", self.seeds),
                         ("status", self.status)):  # fmt: skip
            if len(arr) != n:
                p.append(f"meta/{key} has {len(arr)} entries, meta/episode_ends {n}")
        starts = _safe_array(self._group, "meta/episode_starts", self.url)
        if starts is not None:
            s = np.asarray(starts[:], dtype=np.int64)
            if s.shape != self.episode_starts.shape or np.any(s != self.episode_starts):
                p.append("meta/episode_starts disagrees with meta/episode_ends")
        cl = self.chunk_len
        if not isinstance(cl, int) or cl <= 0:
            p.append(f"chunk_len {cl!r} is not a positive integer")
            cl = None
        elif n and np.any(ends % cl):
            p.append(f"episode ends are not multiples of chunk_len {cl}: episodes do not own "
                     "whole chunks")  # fmt: skip
        status = self.status
        for code, label in ((PENDING, "pending"), (FAILED, "failed")):
            bad = [int(i) for i in np.nonzero(status == code)[0]]
            if bad and not incomplete_ok:
                more = f" and {len(bad) - 10} more" if len(bad) > 10 else ""
                p.append(f"{len(bad)} episode(s) {label}: {bad[:10]}{more}")
        unknown = sorted({int(s) for s in status} - set(STATUS_NAMES))
        if unknown:
            p.append(f"meta/status holds unknown codes {unknown}")

        # Data arrays: presence, shape, dtype, chunking, finiteness of done episodes. The time
        # axis length is data/t's (the episode ends must reach exactly that far).
        total_steps = self.total_steps
        try:
            total_steps = int(self.array("t").shape[0])
        except DatasetError:
            pass
        if n and int(ends[-1]) != total_steps:
            p.append(f"meta/episode_ends ends at step {int(ends[-1])}, the data has "
                     f"{total_steps} steps")  # fmt: skip
        done = status == DONE if len(status) == n else np.zeros(n, bool)
        for name, shape in self.fields.items():
            try:
                arr = self.array(name)
            except DatasetError as e:
                p.append(str(e).replace(f"{self.url}: ", ""))
                continue
            if arr.dtype != np.float32:
                p.append(f"data/{name} has dtype {arr.dtype}, expected float32")
            if tuple(arr.shape) != (total_steps, *shape):
                p.append(f"data/{name} has shape {list(arr.shape)}, expected "
                         f"{[total_steps, *shape]}")  # fmt: skip
                continue
            if cl is not None and arr.chunks[0] != cl:
                p.append(f"data/{name} is chunked by {arr.chunks[0]} steps, chunk_len is {cl}")
            try:
                p += self._nonfinite(name, arr, done)
            except DatasetError as e:
                p.append(str(e).replace(f"{self.url}: ", ""))
        return p

    def _nonfinite(self, name: str, arr: zarr.Array, done: np.ndarray) -> list[str]:
        """Problems for non-finite values of data/<name> inside done episodes, read a few chunks
        at a time (about 16 MiB) so that memory stays bounded."""
        step_size = int(np.prod(arr.shape[1:], dtype=np.int64)) or 1
        chunk = int(arr.chunks[0])
        block = chunk * max(1, (1 << 22) // (chunk * step_size))
        ends = self.episode_ends
        bad_eps: dict[int, int] = {}
        for lo in range(0, arr.shape[0], block):
            x = np.asarray(arr[lo:lo + block]).reshape(-1, step_size)
            rows = np.nonzero(~np.isfinite(x).all(axis=1))[0]
            if len(rows) == 0:
                continue
            eps = np.searchsorted(ends, rows + lo, side="right")
            for r, e in zip(rows, eps):
                if e < len(done) and done[e]:
                    bad_eps.setdefault(int(e), int(r + lo))
        if not bad_eps:
            return []
        items = sorted(bad_eps.items())
        shown = ", ".join(f"{e} (step {s})" for e, s in items[:5])
        more = f" and {len(items) - 5} more" if len(items) > 5 else ""
        return [f"data/{name}: non-finite values in done episode(s) {shown}{more}"]


def validate_dataset(url: str | os.PathLike, *, storage_options: dict | None = None) -> list[str]:
    """Problems of the dataset at `url` (empty = valid). A dataset that cannot even be opened
    gives one problem, the reason, instead of an exception."""
    try:
        ds = open_dataset(url, storage_options=storage_options)
    except DatasetError as e:
        return [str(e)]
    with ds:
        return ds.validate()


# --------------------------------------------------------------------------------------------
# Sharing
# --------------------------------------------------------------------------------------------

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed entry times: the same dataset packs to the same bytes


def pack(directory: str | os.PathLike, out_zip: str | os.PathLike, *, overwrite: bool = False,
         check: bool = True) -> Path:  # fmt: skip
    """Pack a complete dataset folder into a .zarr.zip (ZIP_STORED), atomically.

    check: refuse a dataset that validate() finds problems in (pending episodes included).
    The zip is written to a hidden temporary file beside `out_zip`, flushed to disk and renamed;
    an existing out_zip is refused (DatasetExistsError) unless overwrite. Returns the zip path.
    """
    src = Path(directory).expanduser()
    out = Path(out_zip).expanduser()
    if not src.is_dir():
        raise DatasetError(f"cannot pack {src}: not a dataset folder")
    with open_dataset(src) as ds:
        if check:
            problems = ds.validate()
            if problems:
                more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
                raise DatasetError(f"cannot pack {src}: {problems[0]}{more}")
    if (out.exists() or out.is_symlink()) and not overwrite:
        raise DatasetExistsError(f"{out} already exists; use overwrite to replace it")
    if out.is_dir():
        raise DatasetError(f"cannot pack to {out}: it is a folder")
    if out.absolute().is_relative_to(src.absolute()):
        raise DatasetError(f"cannot pack {src} into a file inside itself ({out})")
    parent = out.absolute().parent
    if not parent.is_dir():
        raise DatasetError(f"cannot pack to {out}: folder {parent} does not exist")
    tmp = parent / f".{out.name}.{uuid.uuid4().hex[:12]}.partial"
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for file in sorted(src.rglob("*")):
                # Skip folders and zarr's own half-written temporaries (*.partial).
                if not file.is_file() or file.name.endswith(".partial"):
                    continue
                info = zipfile.ZipInfo(file.relative_to(src).as_posix(), date_time=_ZIP_DATE)
                info.compress_type = zipfile.ZIP_STORED
                info.external_attr = 0o644 << 16
                size = file.stat().st_size
                with open(file, "rb") as fin, zf.open(info, "w",
                                                      force_zip64=size > (1 << 31)) as fout:  # fmt: skip
                    shutil.copyfileobj(fin, fout, 1 << 20)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        if overwrite:
            os.replace(tmp, out)
        else:
            # link + unlink: refuses (FileExistsError) if someone created `out` meanwhile.
            os.link(tmp, out)
            os.unlink(tmp)
    except FileExistsError:
        tmp.unlink(missing_ok=True)
        raise DatasetExistsError(f"{out} already exists; use overwrite to replace it") from None
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise DatasetError(f"cannot pack to {out}: {one_line(e)}") from None
    return out


def unpack(zip_path: str | os.PathLike, directory: str | os.PathLike, *,
           overwrite: bool = False) -> Path:  # fmt: skip
    """Unpack a .zarr.zip into a dataset folder.

    Every entry name is checked first: an absolute path, one that leaves the target folder
    ("zip slip"), a link or a duplicate is refused with DatasetError naming the entry. The folder
    is built beside the target and renamed into place; an existing target is refused
    (DatasetExistsError) unless overwrite and it is a warp-dmpc dataset. Returns the folder.
    """
    zp = Path(zip_path).expanduser()
    dst = Path(directory).expanduser()
    where = str(zp)
    try:
        zf = zipfile.ZipFile(zp)
    except (zipfile.BadZipFile, OSError) as e:
        raise DatasetError(f"cannot unpack {where}: {one_line(e)}") from None
    with zf:
        _check_zip_entries(zf, where)
        if dst.exists() or dst.is_symlink():
            if not (dst.is_dir() and not any(dst.iterdir())):
                if not overwrite:
                    raise DatasetExistsError(f"{dst} already exists; use overwrite to replace it")
                if not _is_dataset_dir(dst):
                    raise DatasetExistsError(f"{dst} exists and is not a warp-dmpc dataset; "
                                             "refusing to replace it")  # fmt: skip
        parent = dst.absolute().parent
        if not parent.is_dir():
            raise DatasetError(f"cannot unpack to {dst}: folder {parent} does not exist")
        try:  # replace only a target that was there, and checked, above
            with atomic_folder(dst, "unpacking", replace=dst.exists() or dst.is_symlink()) as tmp:
                root = tmp.resolve()
                for info in zf.infolist():
                    if info.is_dir():
                        continue
                    target = (root / info.filename).resolve()
                    if not target.is_relative_to(root):  # belt and braces after the name check
                        raise DatasetError(f"{where}: zip entry {info.filename!r} leaves the target "
                                           "folder; refused")  # fmt: skip
                    target.parent.mkdir(parents=True, exist_ok=True)
                    with zf.open(info) as fin, open(target, "wb") as fout:
                        shutil.copyfileobj(fin, fout, 1 << 20)
                open_dataset(tmp).close()  # it must be a dataset before it takes the name
        except OSError as e:
            raise DatasetError(f"cannot unpack to {dst}: {one_line(e)}") from None
    return dst


__all__ = [
    "DatasetWriter",
    "TrajectoryDataset",
    "check_dataset_robot",
    "check_replaceable",
    "open_dataset",
    "validate_dataset",
    "pack",
    "unpack",
]
