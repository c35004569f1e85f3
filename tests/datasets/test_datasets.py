"""Trajectory datasets: write, resume, share and validate (warp_dmpc.datasets)."""

from __future__ import annotations

import functools
import http.server
import multiprocessing as mp
import os
import re
import threading
import zipfile
from pathlib import Path

import numpy as np
import pytest
import zarr

from warp_dmpc.core.errors import DmpcError
from warp_dmpc.datasets import (
    DONE,
    FAILED,
    PENDING,
    DatasetError,
    DatasetExistsError,
    DatasetWriter,
    choose_chunk_len,
    config_sha256,
    open_dataset,
    pack,
    unpack,
    validate_dataset,
)

N_JOINTS, N_LINKS = 3, 2
FIELDS = {
    "t": (),
    "q": (N_JOINTS,),
    "qd": (N_JOINTS,),
    "tau": (N_JOINTS,),
    "tau_mismatch": (N_JOINTS,),
    "wrench": (N_LINKS, 6),
    "payload_mass": (),
}
LENGTHS = [300, 500, 200]  # gcd 100: chunk 100, episodes own 3, 5 and 2 chunks
SCENARIOS = ["a", "b", "a"]
SEEDS = [11, 12, 13]
CONFIG = {"robot": "planar3", "episodes": 3, "dt": [0.001, 0.01], "scenario": {"a": 1}}
MJCF = "<mujoco model='planar3'><worldbody/></mujoco>"


def attrs(config=CONFIG):
    return {"robot": "planar3", "mjcf": MJCF, "dt_sim": 0.001, "dt_ctrl": 0.01,
            "config": config}  # fmt: skip


def episode_arrays(index: int, length: int, salt: int = 0) -> dict[str, np.ndarray]:
    """Random float32 arrays for one episode, the same in every process for (index, salt)."""
    rng = np.random.default_rng(1000 * salt + index)
    out = {k: rng.standard_normal((length, *s)).astype(np.float32) for k, s in FIELDS.items()}
    out["t"] = np.arange(length, dtype=np.float32) * 0.01
    return out


def make(path: Path, write=(0, 1, 2), **kw) -> DatasetWriter:
    w = DatasetWriter.create(path, attrs=attrs(), fields=FIELDS, episode_lengths=LENGTHS,
                             scenarios=SCENARIOS, seeds=SEEDS, **kw)  # fmt: skip
    for i in write:
        w.write_episode(i, episode_arrays(i, LENGTHS[i]))
    return w


def one_line(e: BaseException) -> str:
    text = str(e)
    assert "\n" not in text and text, repr(text)
    assert isinstance(e, DmpcError)
    return text


def file_bytes(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


# ---------------------------------------------------------------------------------------------


def test_choose_chunk_len():
    assert choose_chunk_len(LENGTHS) == 100
    assert choose_chunk_len([8192 * 3, 8192 * 2]) == 8192
    assert choose_chunk_len([20000, 30000]) == 5000  # largest divisor of 10000 not above 8192
    assert choose_chunk_len([1000]) == 1000
    with pytest.raises(DatasetError, match="multiples of 0.1 s"):
        choose_chunk_len([150, 250])  # gcd 50
    with pytest.raises(DatasetError):
        choose_chunk_len([])


def test_round_trip(tmp_path):
    w = make(tmp_path / "ds")
    assert w.chunk_len == 100 and w.pending_episodes() == []
    with open_dataset(tmp_path / "ds") as ds:
        assert ds.n_episodes == 3 and ds.total_steps == 1000
        assert ds.episode_ends.tolist() == [300, 800, 1000]
        assert ds.scenarios == SCENARIOS and ds.seeds.tolist() == SEEDS
        assert ds.status.tolist() == [DONE] * 3
        assert ds.fields == FIELDS
        for i, n in enumerate(LENGTHS):
            got, want = ds.episode(i), episode_arrays(i, n)
            assert set(got) == set(want)
            for k in want:
                assert got[k].dtype == np.float32
                np.testing.assert_array_equal(got[k], want[k])
        assert [i for i, _ in ds.episodes("a")] == [0, 2]
        a = ds.attrs
        assert a["schema"] == "warp-dmpc/trajectories" and a["schema_version"] == 1
        assert a["config_sha256"] == config_sha256(CONFIG) and a["chunk_len"] == 100
        assert a["fields"]["q"] == {"shape": [3], "unit": "rad", "description": "true joint positions"}
        assert a["package_versions"]["zarr"] == zarr.__version__
        info = ds.info()
        assert info["scenarios"]["a"] == {"episodes": 2, "done": 2, "pending": 0, "failed": 0,
                                          "steps": 500}  # fmt: skip
        assert info["transitions"] == 997
        assert info["bytes_uncompressed"] == 1000 * 4 * (1 + 4 * 3 + 12 + 1)
        assert info["bytes_stored"] > 0
        assert ds.validate() == []
    # Plain zarr sees the documented layout.
    g = zarr.open_group(tmp_path / "ds", mode="r")
    assert g["data/q"].chunks == (100, 3) and g["data/wrench"].shape == (1000, 2, 6)
    assert g["meta/status"].chunks == (1,)


def test_transitions_stay_inside_episodes(tmp_path):
    make(tmp_path / "ds")
    ds = open_dataset(tmp_path / "ds")
    tr = ds.transitions()
    assert len(tr) == sum(n - 1 for n in LENGTHS)
    x, u, x_next, d = tr[0]
    assert x.shape == (6,) and u.shape == (3,) and x_next.shape == (6,) and d.shape == (3,)
    ends = np.cumsum([n - 1 for n in LENGTHS])
    for i, n in enumerate(LENGTHS):
        e = episode_arrays(i, n)
        state = np.concatenate([e["q"], e["qd"]], axis=1)
        lo = ends[i] - (n - 1)
        np.testing.assert_array_equal(tr.x[lo:ends[i]].numpy(), state[:-1])
        np.testing.assert_array_equal(tr.x_next[lo:ends[i]].numpy(), state[1:])
        np.testing.assert_array_equal(tr.u[lo:ends[i]].numpy(), e["tau"][:-1])
        np.testing.assert_array_equal(tr.disturbance[lo:ends[i]].numpy(), e["tau_mismatch"][:-1])
        assert (tr.episode[lo:ends[i]] == i).all()
    # The last transition of episode 0 ends at its own last step, not the first of episode 1.
    first_of_next = np.concatenate([episode_arrays(1, 500)["q"][0], episode_arrays(1, 500)["qd"][0]])
    assert not np.array_equal(tr.x_next[ends[0] - 1].numpy(), first_of_next)
    assert len(ds.transitions(episodes=[2])) == 199


def test_pending_failed_and_bad_episode_input(tmp_path):
    w = make(tmp_path / "ds", write=(1,))
    assert w.pending_episodes() == [0, 2]
    w.mark_failed(2, "IK failed\nat t = 1.2 s")
    assert w.pending_episodes() == [0, 2] and w.pending_episodes(include_failed=False) == [0]
    ds = open_dataset(tmp_path / "ds")
    assert ds.status.tolist() == [PENDING, DONE, FAILED]
    problems = ds.validate()
    assert any("pending: [0]" in p for p in problems) and any("failed: [2]" in p for p in problems)
    assert not any("non-finite" in p for p in problems)  # unwritten chunks of pending ones
    with pytest.raises(DatasetError, match="pending"):
        ds.episode(0)
    assert np.isnan(ds.episode(0, allow_incomplete=True)["q"]).all()  # fill value
    assert len(ds.transitions()) == 499
    assert zarr.open_group(tmp_path / "ds")["meta/failure"][2] == "IK failed at t = 1.2 s"

    good = episode_arrays(0, 300)
    for bad, msg in [
        ({k: v for k, v in good.items() if k != "qd"}, "missing qd"),
        ({**good, "extra": good["t"]}, "unknown extra"),
        ({**good, "q": good["q"][:-1]}, r"shape \(299, 3\)"),
        ({**good, "q": np.where(np.arange(300)[:, None] == 7, np.nan, good["q"])}, "step 7"),
        ({**good, "qd": good["qd"] * np.float64(1e300)}, "not finite"),
    ]:
        with pytest.raises(DatasetError, match=msg) as e:
            w.write_episode(0, bad)
        one_line(e.value)
    assert w.pending_episodes(include_failed=False) == [0]
    # A failed episode written again is done and loses its failure message.
    w.write_episode(2, episode_arrays(2, 200))
    assert w.pending_episodes() == [0]
    assert zarr.open_group(tmp_path / "ds")["meta/failure"][2] == ""


def test_resume_checks_the_config(tmp_path):
    make(tmp_path / "ds", write=(0,))
    w = DatasetWriter.open_for_resume(tmp_path / "ds", config_sha256=config_sha256(CONFIG))
    assert w.pending_episodes() == [1, 2]
    other = config_sha256({**CONFIG, "episodes": 4})
    with pytest.raises(DatasetError) as e:
        DatasetWriter.open_for_resume(tmp_path / "ds", config_sha256=other)
    assert other in one_line(e.value) and config_sha256(CONFIG) in str(e.value)
    (tmp_path / "plain").mkdir()
    for path in (tmp_path / "plain", tmp_path / "missing"):
        with pytest.raises(DatasetError) as e:
            DatasetWriter.open_for_resume(path, config_sha256=other)
        one_line(e.value)


def _write_in_worker(writer: DatasetWriter, indices: list[int]) -> None:
    for i in indices:
        writer.write_episode(i, episode_arrays(i, LENGTHS[i]))


def test_concurrent_writers_match_sequential(tmp_path):
    seq = make(tmp_path / "seq")
    par = make(tmp_path / "par", write=())
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_write_in_worker, args=(par, idx)) for idx in ([0, 2], [1])]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    assert par.pending_episodes() == [] and seq.pending_episodes() == []
    a, b = open_dataset(tmp_path / "seq"), open_dataset(tmp_path / "par")
    for name in FIELDS:
        np.testing.assert_array_equal(a.array(name)[:], b.array(name)[:])
    # Chunk files are byte-identical too (same codec, same data).
    fa, fb = file_bytes(tmp_path / "seq" / "data"), file_bytes(tmp_path / "par" / "data")
    assert fa == fb


def test_rewriting_an_episode_leaves_other_chunks_alone(tmp_path):
    w = make(tmp_path / "ds")
    root = tmp_path / "ds"
    before = file_bytes(root)
    w.write_episode(1, episode_arrays(1, 500, salt=1))
    after = file_bytes(root)
    assert before.keys() == after.keys()
    changed = {k for k in before if before[k] != after[k]}
    # Episode 1 owns time chunks 3..7 of every field; nothing else may change.
    own = {f"data/{f}/c/{c}" + "/0" * len(s) for f, s in FIELDS.items() for c in range(3, 8)}
    assert changed and changed <= own
    ds = open_dataset(root)
    np.testing.assert_array_equal(ds.episode(1)["q"], episode_arrays(1, 500, salt=1)["q"])
    np.testing.assert_array_equal(ds.episode(0)["q"], episode_arrays(0, 300)["q"])


def test_pack_and_unpack(tmp_path):
    make(tmp_path / "ds")
    out = pack(tmp_path / "ds", tmp_path / "ds.zarr.zip")
    with zipfile.ZipFile(out) as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_STORED}
    a, b = open_dataset(tmp_path / "ds"), open_dataset(out)
    assert b.attrs == a.attrs and b.validate() == []
    for i in range(3):
        for k, v in a.episode(i).items():
            np.testing.assert_array_equal(b.episode(i)[k], v)
    b.close()
    with pytest.raises(DatasetExistsError):
        pack(tmp_path / "ds", out)
    first = out.read_bytes()
    pack(tmp_path / "ds", out, overwrite=True)
    assert out.read_bytes() == first  # fixed entry times: packing is reproducible
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporaries left
    back = unpack(out, tmp_path / "back")
    assert file_bytes(back) == file_bytes(tmp_path / "ds")
    # An incomplete dataset is not packed.
    make(tmp_path / "half", write=(0,))
    with pytest.raises(DatasetError, match="pending") as e:
        pack(tmp_path / "half", tmp_path / "half.zarr.zip")
    one_line(e.value)
    assert not (tmp_path / "half.zarr.zip").exists()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    """Static files, quietly, with single byte ranges (which remote zips are read through)."""

    def log_message(self, *args):
        pass

    def do_GET(self):
        path = self.translate_path(self.path)
        m = re.fullmatch(r"bytes=(\d*)-(\d*)", self.headers.get("Range", ""))
        if m is None or not os.path.isfile(path):
            return super().do_GET()
        size = os.path.getsize(path)
        first, last = m.groups()
        lo = int(first) if first else max(size - int(last), 0)
        hi = min(int(last), size - 1) if first and last else size - 1
        with open(path, "rb") as f:
            f.seek(lo)
            body = f.read(hi - lo + 1)
        self.send_response(206)
        self.send_header("Content-Range", f"bytes {lo}-{hi}/{size}")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


class _Server(http.server.ThreadingHTTPServer):
    request_queue_size = 128  # zarr asks for many chunks at once; the default 5 stalls on SYNs
    daemon_threads = True


def test_read_over_http(tmp_path):
    make(tmp_path / "ds")
    server = _Server(("127.0.0.1", 0), functools.partial(_QuietHandler, directory=str(tmp_path)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/ds"
        remote, local = open_dataset(url), open_dataset(tmp_path / "ds")
        assert remote.attrs == local.attrs and remote.scenarios == SCENARIOS
        np.testing.assert_array_equal(remote.episode(1)["wrench"], local.episode(1)["wrench"])
        assert len(remote.transitions()) == 997
        assert remote.validate() == []
        assert remote.info()["bytes_stored"] is None
        with pytest.raises(DatasetError) as e:
            open_dataset(url + "-missing")
        assert "not a warp-dmpc dataset" in one_line(e.value)
        # A packed zip is read over HTTP too, its entry names checked first.
        pack(tmp_path / "ds", tmp_path / "ds.zarr.zip")
        z = open_dataset(url + ".zarr.zip")
        np.testing.assert_array_equal(z.episode(2)["q"], local.episode(2)["q"])
        _evil_zip(tmp_path / "evil.zarr.zip", "../escape.txt", tmp_path / "ds")
        with pytest.raises(DatasetError, match="leaves the target folder"):
            open_dataset(url.removesuffix("/ds") + "/evil.zarr.zip")
    finally:
        server.shutdown()
        server.server_close()


def _edit(root: Path, fn) -> None:
    g = zarr.open_group(root, mode="r+", zarr_format=3)
    fn(g)


def test_validate_catches_damage(tmp_path):
    def damaged(name, fn):
        make(tmp_path / name)
        _edit(tmp_path / name, fn)
        return validate_dataset(tmp_path / name)

    def nan(g):
        g["data/qd"][420] = np.nan  # episode 1, time chunk 4

    assert damaged("nan", nan) == [
        "data/qd: non-finite values in done episode(s) 1 (step 420)"
    ]

    def truncate(g):
        g["meta/episode_ends"].resize((2,))

    problems = damaged("ends", truncate)
    assert any("meta/episode_ends ends at step 800, the data has 1000 steps" in p for p in problems)
    assert any("meta/seed has 3 entries" in p for p in problems)

    problems = damaged("hash", lambda g: g.attrs.update(mjcf_sha256="0" * 64))
    assert len(problems) == 1 and "mjcf_sha256" in problems[0]

    problems = damaged("v0", lambda g: g.attrs.update(schema_version=0))
    assert problems == ["schema_version 0 is not a known version (1)"]

    # A newer version is refused on open, with one line.
    problems = damaged("v2", lambda g: g.attrs.update(schema_version=2))
    assert len(problems) == 1 and "upgrade warp-dmpc" in problems[0]
    with pytest.raises(DatasetError) as e:
        open_dataset(tmp_path / "v2")
    one_line(e.value)

    # A chunk file lost from a done episode reads as the NaN fill value.
    make(tmp_path / "lost")
    (tmp_path / "lost" / "data" / "q" / "c" / "9" / "0").unlink()
    assert validate_dataset(tmp_path / "lost") == [
        "data/q: non-finite values in done episode(s) 2 (step 900)"
    ]


def _evil_zip(path: Path, name: str, good: Path) -> None:
    with zipfile.ZipFile(path, "w") as zf:
        for p in sorted(good.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(good).as_posix())
        zf.writestr(name, b"pwned")


@pytest.mark.parametrize("entry", ["../escape.txt", "data/../../escape.txt", "/tmp/abs.txt",
                                   "C:/windows.txt"])  # fmt: skip
def test_zip_slip_refused(tmp_path, entry):
    make(tmp_path / "ds")
    evil = tmp_path / "evil.zarr.zip"
    _evil_zip(evil, entry, tmp_path / "ds")
    with pytest.raises(DatasetError) as e:
        open_dataset(evil)
    assert repr(entry) in one_line(e.value)
    with pytest.raises(DatasetError) as e:
        unpack(evil, tmp_path / "out" / "x")
    assert repr(entry) in one_line(e.value)
    with pytest.raises(DatasetError):
        unpack(evil, tmp_path / "x")
    assert not (tmp_path / "x").exists() and not (tmp_path / "escape.txt").exists()


def test_existing_output_refused_and_overwrite_is_safe(tmp_path):
    make(tmp_path / "ds", write=(0,))
    with pytest.raises(DatasetExistsError) as e:
        make(tmp_path / "ds")
    one_line(e.value)
    assert open_dataset(tmp_path / "ds").status.tolist() == [DONE, PENDING, PENDING]
    # A failing overwrite (bad arguments) leaves the old dataset as it was.
    with pytest.raises(DatasetError):
        DatasetWriter.create(tmp_path / "ds", attrs=attrs(), fields=FIELDS, episode_lengths=[50],
                             scenarios=["a"], seeds=[1], overwrite=True)  # fmt: skip
    assert open_dataset(tmp_path / "ds").status.tolist() == [DONE, PENDING, PENDING]
    make(tmp_path / "ds", write=(), overwrite=True)
    assert open_dataset(tmp_path / "ds").status.tolist() == [PENDING] * 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no temporaries left
    # A folder that is not a dataset is never replaced; an empty one is used.
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "precious.txt").write_text("keep me")
    with pytest.raises(DatasetExistsError, match="not a warp-dmpc dataset"):
        make(tmp_path / "home", overwrite=True)
    assert (tmp_path / "home" / "precious.txt").read_text() == "keep me"
    (tmp_path / "empty").mkdir()
    make(tmp_path / "empty", write=())
    # Missing parent, read-only target: one-line errors.
    with pytest.raises(DatasetError, match="does not exist") as e:
        make(tmp_path / "no" / "such" / "ds")
    one_line(e.value)


def test_read_only_target_refused(tmp_path):
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        target = ro / "ds"
    elif Path("/sys").is_dir():
        target = Path("/sys/warp-dmpc-test-ds")  # root ignores modes; sysfs refuses new folders
    else:
        pytest.skip("running as root without a read-only folder to try")
    with pytest.raises(DatasetError) as e:
        make(target)
    assert "cannot create dataset" in one_line(e.value)


def test_opening_non_datasets_refused(tmp_path):
    (tmp_path / "folder").mkdir()
    (tmp_path / "file.txt").write_text("hello")
    zarr.open_group(tmp_path / "group", mode="w").attrs["x"] = 1
    zarr.open_group(tmp_path / "other", mode="w").attrs["schema"] = "someone/else"
    zarr.open_group(tmp_path / "v2", mode="w", zarr_format=2)
    for path, msg in [
        (tmp_path / "folder", "not a warp-dmpc dataset"),
        (tmp_path / "missing", "no such file or folder"),
        (tmp_path / "file.txt", "not a zip"),
        (tmp_path / "group", "no 'schema' attribute"),
        (tmp_path / "other", "someone/else"),
        (tmp_path / "v2", "not a warp-dmpc dataset"),
        ("nosuchprotocol://x/y", "cannot open"),
    ]:
        with pytest.raises(DatasetError, match=msg) as e:
            open_dataset(path)
        one_line(e.value)


def test_create_removes_the_temporary_folder_of_a_killed_create(tmp_path):
    stale = tmp_path / ".d.zarr.0123456789ab.creating"
    (stale / "data").mkdir(parents=True)
    w = DatasetWriter.create(tmp_path / "d.zarr", attrs=attrs(), fields=FIELDS, episode_lengths=LENGTHS,
                             scenarios=SCENARIOS, seeds=SEEDS)
    assert w.n_episodes == 3 and not stale.exists()


def test_untrusted_folders_zips_and_servers_cannot_hang_or_exhaust_memory(tmp_path, monkeypatch):
    """A chunk linked to /dev/zero (read until MemoryError), metadata too large to be a dataset's
    (a zip bomb's zarr.json) and a server that accepts and never answers (aiohttp waits 300 s):
    each is a one-line DatasetError, the last after the read timeout."""
    import socket
    import time

    from warp_dmpc.datasets import store

    make(tmp_path / "ds")
    chunk = next(p for p in sorted((tmp_path / "ds" / "data").rglob("*")) if p.is_file() and p.name != "zarr.json")
    chunk.unlink()
    chunk.symlink_to("/dev/zero")
    with pytest.raises(DatasetError, match="is a symbolic link; refused") as e:
        open_dataset(tmp_path / "ds")
    one_line(e.value)
    make(tmp_path / "ok")
    pack(tmp_path / "ok", tmp_path / "ok.zarr.zip")
    monkeypatch.setattr(store, "MAX_METADATA_BYTES", 256)  # the root zarr.json is larger than that
    for url in (tmp_path / "ok", tmp_path / "ok.zarr.zip"):
        with pytest.raises(DatasetError, match="bytes of metadata, more than 256; refused") as e:
            open_dataset(url)
        one_line(e.value)
    monkeypatch.setattr(store, "HTTP_TIMEOUTS", {"sock_connect": 1.0, "sock_read": 1.0})
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen(8)  # accepts connections (the kernel does) and never answers
    try:
        start = time.perf_counter()
        with pytest.raises(DatasetError) as e:
            open_dataset(f"http://127.0.0.1:{silent.getsockname()[1]}/ds")
        one_line(e.value)
        assert time.perf_counter() - start < 20
    finally:
        silent.close()


@pytest.mark.parametrize("damage", [b"\x00" * 3, os.urandom(64)])  # truncated, corrupt
def test_a_chunk_that_does_not_decode_is_a_dataset_error_not_a_crash(tmp_path, damage):
    """blosc's RuntimeError on a corrupt or truncated chunk reached validate, train and pack as a
    traceback: validate lists it as a problem, every read is one DatasetError line."""
    make(tmp_path / "ds")
    chunk = next(p for p in sorted((tmp_path / "ds" / "data" / "q").rglob("*")) if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(damage)
    with open_dataset(tmp_path / "ds") as ds:
        problems = ds.validate()
        assert any(p.startswith("data/q: a chunk cannot be read") for p in problems), problems
        with pytest.raises(DatasetError, match="data/q: a chunk cannot be read") as e:
            ds.episode(0)
        one_line(e.value)
    with pytest.raises(DatasetError, match="a chunk cannot be read") as e:
        pack(tmp_path / "ds", tmp_path / "ds.zarr.zip")
    one_line(e.value)
    assert not (tmp_path / "ds.zarr.zip").exists()
