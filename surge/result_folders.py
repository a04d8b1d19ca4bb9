"""The result folders of ``surge infer``: one per input image, written whole or not at all, and never
in the place of another input's result.

* Names (:func:`plan_result_folders`): an image's result folder keeps its path relative to the input
  folder and is named after its stem (``sub/photo.jpg`` -> ``OUT/sub/photo``), unless that name is
  taken: by another image of the same stem (``x.jpg`` and ``x.png``), by a folder that holds other
  inputs' results (``a.png`` beside ``a/b.png``), by an earlier run's result of another image (its
  ``camera.json`` names the image it came from: ``x.png`` there, ``x.jpg`` now), or by something in
  ``OUT`` that is not a result. Then it is named after the whole file name (``OUT/x.jpg``,
  ``OUT/a.png``). A result is replaced only by a new result of the same image (same relative path).
* Writes (:func:`write_atomically`): into a hidden ``.NAME.partial-PID-HOST-*`` folder beside the
  target (``HOST``: a tag of the writer's host name), renamed into place when complete; an older
  result of the same name is set aside as ``.NAME.old-PID-HOST-*`` and deleted only once the new one
  is in place.
* Leftovers of an interrupted run (:func:`remove_leftovers`): a later run (``surge infer`` cleans its
  output folder when it starts and when it ends) removes the ``.partial-`` folders whose writer no
  longer runs on this host, and puts back an ``.old-`` result whose replacement never arrived. A
  folder of a live writer, of one on another host (whose processes cannot be seen from here), or one
  holding anything that is not a result file is never touched.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import json
import os
import re
import shutil
import socket
import tempfile
from pathlib import Path
from typing import Callable, Iterable

# Every file a result folder may hold (what write_outputs writes, with or without OpenCV / trimesh).
RESULT_FILES = frozenset({"depth_map_colorized.png", "point_map.npy", "point_map.exr", "point_normals_map.png",
                          "point_cloud.ply", "mesh.glb", "camera.json"})
COMPLETE_MARKER = "camera.json"  # written last
SOURCE_KEY = "image"  # camera.json's record of the image (relative to the input folder) the result is of
# Names of earlier releases lack the host tag, the first ones the pid too: such a writer counts as this host's.
_LEFTOVER = re.compile(r"^\.(?P<name>.+)\.(?P<kind>partial|old)-(?:(?P<pid>\d+)-(?:h(?P<host>[0-9a-f]{8})-)?)?[^/-]*$")


class ResultFolderError(Exception):
    """A result folder that cannot be named or written without touching what is not ours."""


def _key(path: Path) -> tuple[str, ...]:
    return tuple(part.casefold() for part in path.parts)  # case-insensitive file systems merge these


def is_result_folder(folder: Path) -> bool:
    """A folder that holds nothing but result files (an earlier result, or nothing at all)."""
    try:
        return folder.is_dir() and all(entry.name in RESULT_FILES for entry in folder.iterdir())
    except OSError:
        return False


def result_source(folder: Path) -> str | None:
    """The image (path relative to its input folder) whose result ``folder`` holds, as its camera.json
    records it; None where it records none (or cannot be read)."""
    try:
        source = json.loads((folder / COMPLETE_MARKER).read_text()).get(SOURCE_KEY)
    except (OSError, ValueError, AttributeError):
        return None
    return source if isinstance(source, str) else None


def _free(target: Path, source: str) -> bool:
    """Nothing there, or a result folder of ``source`` (or of an image it does not name)."""
    if not target.exists() and not target.is_symlink():
        return True
    return is_result_folder(target) and result_source(target) in (None, source)


def plan_result_folders(images: Iterable[Path], base: Path, out: Path) -> dict[Path, Path]:
    """image -> its result folder under ``out`` (see the module docstring); ResultFolderError when two
    images would still share one, or a name is taken by something that is not a result."""
    relative = {image: image.relative_to(base) for image in images}
    stems = collections.Counter((_key(rel.parent), rel.stem.casefold()) for rel in relative.values())
    holders = {_key(parent) for rel in relative.values() for parent in rel.parents if parent != Path(".")}
    plan = {}
    for image, rel in relative.items():
        by_stem = rel.parent / rel.stem
        taken = (stems[(_key(rel.parent), rel.stem.casefold())] > 1 or _key(by_stem) in holders
                 or not _free(out / by_stem, source_name(rel)))
        plan[image] = out / (rel.parent / rel.name if taken else by_stem)
    _check_plan(plan, relative, out)
    return plan


def source_name(relative: Path) -> str:
    """How a result records its image: the path relative to the input folder, with forward slashes."""
    return relative.as_posix()


def _check_plan(plan: dict[Path, Path], relative: dict[Path, Path], out: Path) -> None:
    owners: dict[tuple[str, ...], Path] = {}
    for image, target in plan.items():
        if _key(target) in owners:
            raise ResultFolderError(f"{owners[_key(target)]} and {image} would share the result folder {target} "
                                    "(their names differ only in case): rename one of them")
        owners[_key(target)] = image
        if not _free(target, source_name(relative[image])):
            if is_result_folder(target):
                raise ResultFolderError(f"{target} holds the result of another image ({result_source(target)}), which "
                                        f"the result of {image} would replace: move it or choose another --out")
            raise ResultFolderError(f"{target} exists and holds files that are not a surge infer result "
                                    f"(the result of {image} would replace them): move it or choose another --out")
    for key, image in owners.items():
        for cut in range(len(_key(out)) + 1, len(key)):
            if key[:cut] in owners:
                raise ResultFolderError(f"the result folder of {image} would lie inside that of {owners[key[:cut]]}: "
                                        "rename one of them")


class CreatedFolders:
    """The folders a run made, so that a failed run can remove those it left empty."""

    def __init__(self):
        self.created: list[Path] = []

    def make(self, folder: Path) -> None:
        missing = [p for p in [folder, *folder.parents] if not p.exists()]
        for path in reversed(missing):
            path.mkdir(exist_ok=True)
            self.created.append(path)

    def remove_empty(self) -> None:
        for path in sorted(self.created, key=lambda p: len(p.parts), reverse=True):
            with contextlib.suppress(OSError):
                path.rmdir()  # only succeeds when empty


def host_tag(name: str | None = None) -> str:
    """8 hex digits of the host name: a writer's pid means something only on its own host."""
    return hashlib.sha1((socket.gethostname() if name is None else name).encode()).hexdigest()[:8]


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # ours, from this run's own earlier, failed attempt: nothing writes it now
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # someone else's live process
    return True


def _writer_gone(match: re.Match) -> bool:
    if match["host"] is not None and match["host"] != host_tag():
        return False  # another host's process: alive or not, it cannot be seen from here
    return match["pid"] is None or not _process_alive(int(match["pid"]))


def _holds_only_ours(entry: Path, kind: str, name: str) -> bool:
    """A staging folder holds result files only; a retired one nothing, or the result it set aside."""
    try:
        inside = list(entry.iterdir())
    except OSError:
        return False
    if kind == "partial":
        return all(item.name in RESULT_FILES and not item.is_dir() for item in inside)
    return all(item.name == name and not item.is_symlink() and is_result_folder(item) for item in inside)


def remove_leftovers(folder: Path, name: str | None = None) -> None:
    """Deletes the ``.partial-`` folders in ``folder`` (of result ``name``, or of any) whose writer is
    gone from this host; puts an ``.old-`` result back where its replacement never arrived, else deletes
    it. Folders of the leftover names that hold anything else are left alone."""
    try:
        entries = list(folder.iterdir())
    except OSError:
        return
    for entry in entries:
        match = _LEFTOVER.match(entry.name)
        if not match or entry.is_symlink() or not entry.is_dir() or (name is not None and match["name"] != name):
            continue
        if not _writer_gone(match) or not _holds_only_ours(entry, match["kind"], match["name"]):
            continue
        target = folder / match["name"]
        retired = entry / match["name"]
        if match["kind"] == "old" and retired.is_dir() and not target.exists():
            os.replace(retired, target)
        shutil.rmtree(entry, ignore_errors=True)


def remove_leftovers_below(root: Path) -> None:
    """:func:`remove_leftovers` in ``root`` and every folder below it (hidden ones are not entered)."""
    for folder, subfolders, _ in os.walk(root):
        if any(_LEFTOVER.match(name) for name in subfolders):
            remove_leftovers(Path(folder))
        subfolders[:] = [name for name in subfolders if not name.startswith(".")]


def write_atomically(target: Path, write: Callable[[Path], None], created: CreatedFolders) -> None:
    """Runs ``write(staging_folder)`` and renames the folder to ``target``; a failed or interrupted write
    leaves ``target`` as it was."""
    created.make(target.parent)
    remove_leftovers(target.parent, target.name)
    prefix = f".{target.name}.%s-{os.getpid()}-h{host_tag()}-"
    staging = Path(tempfile.mkdtemp(dir=target.parent, prefix=prefix % "partial"))
    staging.chmod(0o777 & ~_umask())  # mkdtemp makes it private; a result folder should not be
    retired = None
    try:
        write(staging)
        if target.exists():
            retired = Path(tempfile.mkdtemp(dir=target.parent, prefix=prefix % "old"))
            os.replace(target, retired / target.name)
        os.replace(staging, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)  # gone already once renamed
        if retired is not None:
            if not target.exists():
                os.replace(retired / target.name, target)  # the new one never arrived: keep the old
            shutil.rmtree(retired, ignore_errors=True)


def is_complete(folder: Path) -> bool:
    return (folder / COMPLETE_MARKER).is_file()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
