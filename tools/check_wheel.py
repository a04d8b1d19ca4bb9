"""Checks a built wheel of this project: every file git tracks under surge/ and surge_ops/ (modules and
any data they read) is inside, with the build-time surge_ops/_build_info.py and the `surge` command.

    python tools/check_wheel.py dist/surge-0.1.0-py3-none-any.whl
"""

from __future__ import annotations

import pathlib
import subprocess
import sys
import zipfile

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGES = ("surge", "surge_ops")
GENERATED = ("surge_ops/_build_info.py",)
ENTRY_POINT = "surge = surge.cli:main"


def package_files(root: pathlib.Path = ROOT) -> set[str]:
    """The tracked files of the packages (outside a git checkout: every file but caches and builds)."""
    listed = subprocess.run(["git", "ls-files", "--", *PACKAGES], cwd=root, capture_output=True, text=True)
    if listed.returncode == 0 and listed.stdout.strip():
        files = set(listed.stdout.splitlines())
    else:
        files = {path.relative_to(root).as_posix() for package in PACKAGES for path in (root / package).rglob("*")
                 if path.is_file() and "__pycache__" not in path.parts and path.suffix not in (".pyc", ".so")}
    return files | set(GENERATED)


def wheel_problems(wheel: pathlib.Path, expected: set[str]) -> list[str]:
    """What is wrong with ``wheel`` (a file missing, one outside the packages, no `surge` command), empty
    when nothing is."""
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        entry_points = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
        commands = archive.read(entry_points[0]).decode() if entry_points else ""
    problems = [f"missing {name}" for name in sorted(expected - names)]
    problems += [f"unexpected {name}" for name in sorted(names)
                 if name.split("/")[0] not in PACKAGES and ".dist-info/" not in name]
    if ENTRY_POINT not in commands.replace("  ", " "):
        problems.append(f"no console script `{ENTRY_POINT}` in the wheel's entry_points.txt")
    return problems


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    wheel = pathlib.Path(argv[0])
    expected = package_files()
    problems = wheel_problems(wheel, expected)
    for problem in problems:
        print(f"check-wheel: {wheel.name}: {problem}")
    if problems:
        return 1
    print(f"check-wheel: {wheel.name} holds all {len(expected)} files of {' and '.join(PACKAGES)} and the surge command")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
