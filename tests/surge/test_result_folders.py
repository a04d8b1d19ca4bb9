"""Result folders of ``surge infer``: naming without collisions, whole-or-nothing writes, and the
leftovers of interrupted runs."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from surge import result_folders
from surge.result_folders import (CreatedFolders, ResultFolderError, is_result_folder, plan_result_folders,
                                  remove_leftovers, write_atomically)


def files(root: Path, names) -> list[Path]:
    paths = []
    for name in names:
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"x")
        paths.append(path)
    return paths


def planned(tmp_path, names, out_name="out") -> dict[str, str]:
    inputs = tmp_path / "in"
    plan = plan_result_folders(files(inputs, names), inputs, tmp_path / out_name)
    return {str(image.relative_to(inputs)): str(target.relative_to(tmp_path / out_name)) for image, target in plan.items()}


def test_unique_stems_keep_the_relative_path(tmp_path):
    assert planned(tmp_path, ["a.png", "sub/b.jpg", "sub/deeper/c.tif"]) == {
        "a.png": "a", "sub/b.jpg": "sub/b", "sub/deeper/c.tif": "sub/deeper/c"}


def test_stems_that_collide_keep_their_extension(tmp_path):
    assert planned(tmp_path, ["x.jpg", "x.png", "y.png", "sub/x.png"]) == {
        "x.jpg": "x.jpg", "x.png": "x.png", "y.png": "y", "sub/x.png": "sub/x"}


def test_an_image_beside_a_folder_of_its_name_keeps_its_extension(tmp_path):
    assert planned(tmp_path, ["a.png", "a/b.png", "a/c/d.png", "c.png"]) == {
        "a.png": "a.png", "a/b.png": "a/b", "a/c/d.png": "a/c/d", "c.png": "c"}
    assert planned(tmp_path, ["A.png", "a/b.png"], "out2")["A.png"] == "A.png"  # case-insensitive file systems


def test_names_that_differ_only_in_case_are_refused(tmp_path):
    with pytest.raises(ResultFolderError, match=r"X\.PNG and .*x\.png would share the result folder|x\.png and .*X\.PNG"):
        planned(tmp_path, ["x.png", "X.PNG"])


def test_existing_results_are_replaced_and_anything_else_is_kept(tmp_path):
    out = tmp_path / "out"
    files(out, ["old/camera.json", "old/point_map.npy", "mine/notes.txt", "file"])
    assert is_result_folder(out / "old") and not is_result_folder(out / "mine") and not is_result_folder(out / "file")
    assert planned(tmp_path, ["old.png", "mine.png", "file.png", "free.png"]) == {
        "old.png": "old", "mine.png": "mine.png", "file.png": "file.png", "free.png": "free"}
    files(out, ["taken.png/notes.txt", "taken/notes.txt"])
    with pytest.raises(ResultFolderError, match=r"taken\.png exists and holds files that are not a surge infer result"):
        planned(tmp_path, ["taken.png"])


def ok_write(content: bytes = b"new"):
    def write(folder: Path):
        (folder / "camera.json").write_bytes(content)
        (folder / "point_map.npy").write_bytes(content)
    return write


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".partial-" in p.name or ".old-" in p.name)


def test_write_replaces_a_result_whole(tmp_path):
    target = tmp_path / "out" / "x"
    created = CreatedFolders()
    write_atomically(target, ok_write(b"old"), created)
    (target / "mesh.glb").write_bytes(b"old")  # a file the new result will not have
    write_atomically(target, ok_write(b"new"), created)
    assert sorted(p.name for p in target.iterdir()) == ["camera.json", "point_map.npy"]
    assert (target / "camera.json").read_bytes() == b"new"
    assert leftovers(target.parent) == [] and oct(target.stat().st_mode & 0o777) != oct(0o700)


@pytest.mark.parametrize("fault", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_a_failed_write_leaves_the_old_result_and_no_leftovers(tmp_path, fault):
    target = tmp_path / "x"
    created = CreatedFolders()
    write_atomically(target, ok_write(b"old"), created)

    def failing(folder: Path):
        (folder / "camera.json").write_bytes(b"half")
        raise fault

    with pytest.raises(type(fault)):
        write_atomically(target, failing, created)
    assert (target / "camera.json").read_bytes() == b"old" and leftovers(tmp_path) == []


def test_a_fault_between_the_renames_puts_the_old_result_back(tmp_path, monkeypatch):
    target = tmp_path / "x"
    created = CreatedFolders()
    write_atomically(target, ok_write(b"old"), created)
    real_replace, calls = os.replace, []

    def replace(source, destination):
        calls.append(destination)
        if len(calls) == 2:  # the new folder's rename, after the old one was set aside
            raise KeyboardInterrupt
        return real_replace(source, destination)

    monkeypatch.setattr(result_folders.os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        write_atomically(target, ok_write(b"new"), created)
    monkeypatch.setattr(result_folders.os, "replace", real_replace)
    assert (target / "camera.json").read_bytes() == b"old" and leftovers(tmp_path) == []


def dead_pid() -> int:
    pid = 4_000_000
    while True:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return pid
        except PermissionError:
            pass
        pid += 1


def test_leftovers_of_dead_runs_are_removed_and_live_ones_kept(tmp_path):
    dead, live = dead_pid(), os.getppid()
    files(tmp_path, [f".x.partial-{dead}-ab12/camera.json", ".x.partial-zz9_k/camera.json",  # older naming, no pid
                     f".y.partial-{live}-cd34/camera.json", f".y.old-{dead}-ef56/y/camera.json", "z/camera.json",
                     f".z.old-{dead}-gh78/z/camera.json", ".notes.partial"])
    remove_leftovers(tmp_path, "x")
    assert leftovers(tmp_path) == [f".y.old-{dead}-ef56", f".y.partial-{live}-cd34", f".z.old-{dead}-gh78"]
    remove_leftovers(tmp_path)
    assert leftovers(tmp_path) == [f".y.partial-{live}-cd34"]  # a live process may still be writing it
    assert (tmp_path / "y" / "camera.json").is_file()  # its replacement never arrived: put back
    assert (tmp_path / "z" / "camera.json").is_file() and (tmp_path / ".notes.partial").is_file()


def test_staging_folders_name_their_writer_and_its_host(tmp_path, monkeypatch):
    seen = []
    write_atomically(tmp_path / "x", lambda folder: seen.append(folder.name) or ok_write()(folder), CreatedFolders())
    match = result_folders._LEFTOVER.match(seen[0])
    assert (match["name"], match["kind"], int(match["pid"]), match["host"]) == ("x", "partial", os.getpid(), result_folders.host_tag())
    assert result_folders.host_tag("another-host") != result_folders.host_tag()


def test_only_our_staging_folders_of_writers_gone_from_this_host_are_removed(tmp_path):
    dead, live, here = dead_pid(), os.getppid(), result_folders.host_tag()
    elsewhere = result_folders.host_tag(f"elsewhere-{os.urandom(4).hex()}")
    files(tmp_path, [f".a.partial-{dead}-h{here}-k3j4/point_map.npy",  # gone from this host: removed
                     f".b.partial-{live}-h{here}-k3j4/point_map.npy",  # alive: kept
                     f".c.partial-{dead}-h{elsewhere}-k3j4/point_map.npy",  # another host's: cannot tell, kept
                     f".d.partial-{dead}-h{here}-k3j4/notes.txt",  # not a result file: not ours, kept
                     f".e.old-{dead}-h{here}-k3j4/e/camera.json",  # a result set aside and never replaced: put back
                     f".f.old-{dead}-h{here}-k3j4/f/mine/notes.txt",  # set aside, but not a result: kept
                     f".g.partial-{dead}-h{here}-k3j4-x/camera.json"])  # not a name we make: kept
    (tmp_path / f".h.partial-{dead}-h{here}-k3j4").symlink_to(tmp_path / f".a.partial-{dead}-h{here}-k3j4")
    (tmp_path / f".i.partial-{dead}-h{here}-k3j4" / "camera.json").mkdir(parents=True)  # a folder of a file's name
    remove_leftovers(tmp_path)
    assert leftovers(tmp_path) == sorted([f".b.partial-{live}-h{here}-k3j4", f".c.partial-{dead}-h{elsewhere}-k3j4",
                                          f".d.partial-{dead}-h{here}-k3j4", f".f.old-{dead}-h{here}-k3j4",
                                          f".g.partial-{dead}-h{here}-k3j4-x", f".h.partial-{dead}-h{here}-k3j4",
                                          f".i.partial-{dead}-h{here}-k3j4"])
    assert (tmp_path / "e" / "camera.json").is_file() and not (tmp_path / "f").exists()


def test_created_folders_that_stay_empty_are_removed(tmp_path):
    created = CreatedFolders()
    created.make(tmp_path / "a" / "b" / "c")
    created.make(tmp_path / "a" / "kept")
    (tmp_path / "a" / "kept" / "result").write_text("r")
    (tmp_path / "existing").mkdir()
    created.make(tmp_path / "existing")
    created.remove_empty()
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == ["a", "a/kept", "a/kept/result", "existing"]


def test_a_result_of_another_image_keeps_its_folder(tmp_path):
    import json

    out = tmp_path / "out"
    for folder, source in (("x", "x.png"), ("y", None), ("z", "z.png")):
        (out / folder).mkdir(parents=True)
        (out / folder / "camera.json").write_text(json.dumps({} if source is None else {"image": source}))
    names = ["x.jpg", "y.png", "z.png", "sub/x.png"]
    # x holds x.png's result: x.jpg takes its whole name; y records no image (an older run): replaced;
    # z holds z.png's own: replaced; sub/x.png is another folder's x
    assert planned(tmp_path, names) == {"x.jpg": "x.jpg", "y.png": "y", "z.png": "z", "sub/x.png": "sub/x"}
