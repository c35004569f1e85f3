"""The atomic-folder writer that checkpoints and datasets are saved through."""

import errno
import os

import pytest

from warp_dmpc.core import atomic
from warp_dmpc.core.atomic import atomic_folder, one_line, recover


def _names(folder):
    return sorted(p.name for p in folder.iterdir())


def test_the_target_appears_only_complete(tmp_path):
    target = tmp_path / "t"
    with atomic_folder(target, "saving") as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".t.") and tmp.name.endswith(".saving")
        (tmp / "a.txt").write_text("a")
        (tmp / "sub").mkdir()
        (tmp / "sub" / "b.txt").write_text("b")
        assert not target.exists()  # nothing under the name while it is being written
    assert _names(tmp_path) == ["t"]
    assert (target / "a.txt").read_text() == "a" and (target / "sub" / "b.txt").read_text() == "b"


def test_an_exception_inside_leaves_no_temporary_and_the_old_target(tmp_path):
    target = tmp_path / "t"
    target.mkdir()
    (target / "old.txt").write_text("old")
    for error in (ValueError("bad"), KeyboardInterrupt()):
        with pytest.raises(type(error)), atomic_folder(target, "saving", replace=True) as tmp:
            (tmp / "new.txt").write_text("new")
            raise error
        assert _names(tmp_path) == ["t"] and _names(target) == ["old.txt"]
        assert (target / "old.txt").read_text() == "old"


def test_replace_moves_the_old_target_aside_and_removes_it_after(tmp_path):
    target = tmp_path / "t"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with atomic_folder(target, "saving", replace=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert _names(tmp_path) == ["t"] and _names(target) == ["new.txt"]

    seen = []
    real = os.rename

    def spy(src, dst):
        seen.append((os.fspath(src), os.fspath(dst), sorted(os.listdir(tmp_path))))
        real(src, dst)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(os, "rename", spy)
        with atomic_folder(target, "saving", replace=True) as tmp:
            (tmp / "newer.txt").write_text("newer")
    (aside_src, aside, _), (new_src, new_dst, during) = seen
    assert aside_src == str(target) and aside.endswith(".old") and os.path.basename(aside).startswith(".t.")
    assert new_src == str(tmp) and new_dst == str(target)
    assert os.path.basename(aside) in during  # the old one is still there while the new one moves in
    assert _names(tmp_path) == ["t"] and _names(target) == ["newer.txt"]


def test_without_replace_an_existing_target_is_not_replaced(tmp_path):
    target = tmp_path / "t"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with pytest.raises(OSError), atomic_folder(target) as tmp:
        (tmp / "new.txt").write_text("new")
    assert _names(tmp_path) == ["t"] and _names(target) == ["old.txt"]


def test_a_failing_final_rename_puts_the_old_target_back(tmp_path, monkeypatch):
    target = tmp_path / "t"
    target.mkdir()
    (target / "old.txt").write_text("old")
    real, calls = os.rename, []

    def second_fails(src, dst):
        calls.append((src, dst))
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(src, dst)

    monkeypatch.setattr(os, "rename", second_fails)
    with pytest.raises(OSError, match="No space left"), atomic_folder(target, "saving", replace=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert len(calls) == 3  # aside, in (fails), back
    assert _names(tmp_path) == ["t"] and _names(target) == ["old.txt"]


def test_stale_temporaries_of_the_same_suffix_are_removed(tmp_path):
    stale = tmp_path / ".t.0123456789ab.saving"
    (stale / "half").mkdir(parents=True)
    other_suffix = tmp_path / ".t.0123456789ab.creating"
    other_target = tmp_path / ".t.v2.0123456789ab.saving"  # the temporary of "t.v2", not of "t"
    other_suffix.mkdir()
    other_target.mkdir()
    with atomic_folder(tmp_path / "t", "saving"):
        pass
    assert _names(tmp_path) == sorted(["t", other_suffix.name, other_target.name])


def test_recover_puts_back_the_folder_a_kill_left_aside(tmp_path):
    target = tmp_path / "t"
    aside = tmp_path / ".t.0123456789ab.old"
    aside.mkdir()
    (aside / "ok").write_text("")
    invalid = tmp_path / ".t.ba9876543210.old"
    invalid.mkdir()
    os.utime(invalid, (aside.stat().st_mtime + 10,) * 2)  # newer, but refused by the check
    assert recover(target, lambda p: (p / "ok").is_file())
    assert (target / "ok").is_file() and not aside.exists() and invalid.exists()
    assert not recover(target)  # a target that exists is left alone
    assert not recover(tmp_path / "no" / "such" / "t")


def test_recover_takes_the_newest_folder_left_aside(tmp_path):
    older, newer = tmp_path / ".t.0123456789ab.old", tmp_path / ".t.ba9876543210.old"
    for i, folder in enumerate((newer, older)):  # made in this order, then dated the other way
        folder.mkdir()
        (folder / folder.name).write_text("")
        os.utime(folder, (1_000_000 + 10 * (1 - i),) * 2)
    assert recover(tmp_path / "t")
    assert (tmp_path / "t" / newer.name).is_file() and older.exists()


def test_fsync_path_takes_files_and_folders(tmp_path):
    (tmp_path / "f").write_text("x")
    atomic.fsync_path(tmp_path / "f")
    atomic.fsync_path(tmp_path)
    with pytest.raises(FileNotFoundError):
        atomic.fsync_path(tmp_path / "missing")


def test_one_line():
    assert one_line(OSError(errno.ENOSPC, "No space left on device")) == "No space left on device"
    assert one_line(PermissionError(errno.EACCES, "Permission denied", "/x/y")) == "Permission denied: /x/y"
    assert one_line(OSError("no errno here\nsecond")) == "no errno here"
    assert one_line(ValueError("first line\nsecond line\n")) == "first line"
    assert one_line(ValueError("  \n")) == "ValueError"
    assert one_line(KeyboardInterrupt()) == "KeyboardInterrupt"
