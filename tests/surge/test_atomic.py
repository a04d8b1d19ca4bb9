"""Atomic file and folder writes: a reader sees the old version or the new one, never a mix; a write
killed at any step leaves only hidden leftovers, which the next write of the same target removes."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from surge import atomic


def fill(files: dict[str, str]):
    def write(folder: Path) -> None:
        for name, text in files.items():
            (folder / name).write_text(text)

    return write


def contents(folder: Path) -> dict[str, str]:
    return {p.name: p.read_text() for p in sorted(folder.iterdir())}


def hidden(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


class Killed(BaseException):
    """Stands for the process dying: not an Exception, so nothing on the way catches it."""


def test_new_and_replaced_folders_appear_whole(tmp_path):
    target = tmp_path / "ckpt"
    atomic.write_folder(target, fill({"a": "1", "b": "1"}))
    assert contents(target) == {"a": "1", "b": "1"}
    atomic.write_folder(target, fill({"a": "2"}))  # the folder is replaced as a whole: "b" is gone
    assert contents(target) == {"a": "2"} and hidden(tmp_path) == []


@pytest.mark.parametrize("exchange", [True, False], ids=["exchange", "two-renames"])
def test_a_failed_write_leaves_the_old_folder(tmp_path, monkeypatch, exchange):
    if not exchange:
        monkeypatch.setattr(atomic, "_exchange", lambda a, b: False)
    target = tmp_path / "ckpt"
    atomic.write_folder(target, fill({"a": "old"}))

    def half_then_die(folder: Path) -> None:
        (folder / "a").write_text("ne")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic.write_folder(target, half_then_die)
    assert contents(target) == {"a": "old"} and hidden(tmp_path) == []


def test_a_kill_while_writing_leaves_the_old_folder_and_the_next_write_cleans_up(tmp_path, monkeypatch):
    target = tmp_path / "ckpt"
    atomic.write_folder(target, fill({"a": "old"}))
    monkeypatch.setattr(atomic.shutil, "rmtree", lambda *a, **k: None)  # a killed process cleans nothing up

    def killed(folder: Path) -> None:
        (folder / "a").write_text("ne")
        raise Killed

    with pytest.raises(Killed):
        atomic.write_folder(target, killed)
    monkeypatch.undo()
    assert contents(target) == {"a": "old"}
    assert [n.startswith(".ckpt.partial-") for n in hidden(tmp_path)] == [True]
    atomic.write_folder(target, fill({"a": "new"}))
    assert contents(target) == {"a": "new"} and hidden(tmp_path) == []


def test_a_kill_between_the_fallback_renames_loses_nothing_and_the_next_write_recovers(tmp_path, monkeypatch):
    """Without an atomic exchange: old folder renamed aside, then killed before the new one is renamed in.
    The target is absent (nothing half-old half-new to read); both versions survive, hidden."""
    target = tmp_path / "ckpt"
    atomic.write_folder(target, fill({"a": "old"}))
    monkeypatch.setattr(atomic, "_exchange", lambda a, b: False)
    monkeypatch.setattr(atomic.shutil, "rmtree", lambda *a, **k: None)
    real_replace, calls = os.replace, []

    def replace_then_die(src, dst):
        calls.append(dst)
        if len(calls) == 2:
            raise Killed
        real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "replace", replace_then_die)
    with pytest.raises(Killed):
        atomic.write_folder(target, fill({"a": "new"}))
    monkeypatch.undo()
    assert not target.exists()
    kept = sorted(p.read_text() for p in tmp_path.rglob("a"))
    assert kept == ["new", "old"]
    atomic.write_folder(target, fill({"a": "newer"}))
    assert contents(target) == {"a": "newer"} and hidden(tmp_path) == []


def test_the_exchange_is_one_step(tmp_path, monkeypatch):
    """With the exchange, the old folder never leaves the target path: os.replace is not used at all."""
    target = tmp_path / "ckpt"
    atomic.write_folder(target, fill({"a": "old"}))
    probe_a, probe_b = tmp_path / "probe_a", tmp_path / "probe_b"
    probe_a.mkdir(), probe_b.mkdir()
    try:
        supported = atomic._exchange(probe_a, probe_b)
    except OSError:
        supported = False
    if not supported:
        pytest.skip("this file system cannot exchange two folders atomically")
    monkeypatch.setattr(atomic.os, "replace", lambda *a: pytest.fail("os.replace used on an existing target"))
    atomic.write_folder(target, fill({"a": "new"}))
    assert contents(target) == {"a": "new"}


def test_a_folder_with_foreign_entries_is_refused_untouched(tmp_path):
    target = tmp_path / "ckpt"
    target.mkdir()
    (target / "config.json").write_text("old")
    (target / "README.md").write_text("mine")
    (target / ".config.json.abc.tmp").write_text("leftover of an older writer")  # ours: allowed
    with pytest.raises(atomic.FolderNotOwned, match="'README.md'.*new or empty folder"):
        atomic.write_folder(target, fill({"config.json": "new"}), owned=("config.json",))
    assert (target / "README.md").read_text() == "mine" and (target / "config.json").read_text() == "old"
    (target / "README.md").unlink()
    atomic.write_folder(target, fill({"config.json": "new"}), owned=("config.json",))
    assert contents(target) == {"config.json": "new"}


def test_a_file_in_the_way_is_refused(tmp_path):
    (tmp_path / "ckpt").write_text("a file")
    with pytest.raises(FileExistsError, match="not a folder"):
        atomic.write_folder(tmp_path / "ckpt", fill({"a": "1"}))


def test_write_file_replaces_atomically_and_cleans_its_leftovers(tmp_path, monkeypatch):
    path = tmp_path / "latest"
    atomic.write_text(path, "step_1\n")
    monkeypatch.setattr(atomic.os, "replace", lambda *a: (_ for _ in ()).throw(Killed()))
    monkeypatch.setattr(Path, "unlink", lambda *a, **k: None)  # killed: the temp file stays
    with pytest.raises(Killed):
        atomic.write_text(path, "step_2\n")
    monkeypatch.undo()
    assert path.read_text() == "step_1\n" and len(hidden(tmp_path)) == 1
    atomic.write_text(path, "step_3\n")
    assert path.read_text() == "step_3\n" and hidden(tmp_path) == []


def test_leftovers_of_other_targets_are_not_touched(tmp_path):
    (tmp_path / ".other.partial-x").mkdir()
    (tmp_path / ".ckpt2.partial-y").mkdir()
    atomic.write_folder(tmp_path / "ckpt", fill({"a": "1"}))
    assert hidden(tmp_path) == [".ckpt2.partial-y", ".other.partial-x"]


def test_written_files_get_the_umask_permissions_not_private_ones(tmp_path):
    """mkstemp creates its file 0600; the file it becomes is an ordinary one (0666 less the umask)."""
    import os

    from surge import atomic

    path = atomic.write_text(tmp_path / "config.json", "{}")
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask
