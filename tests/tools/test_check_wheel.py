"""check_wheel finds a missing package file, a stray top-level file and a missing `surge` command in a wheel."""

import zipfile

from tools.check_wheel import ENTRY_POINT, package_files, wheel_problems

EXPECTED = {"surge/__init__.py", "surge/cli.py", "surge_ops/__init__.py", "surge_ops/_build_info.py"}
ENTRY_POINTS = f"[console_scripts]\n{ENTRY_POINT}\n"


def write_wheel(path, names, entry_points=ENTRY_POINTS):
    with zipfile.ZipFile(path, "w") as archive:
        for name in names:
            archive.writestr(name, "")
        archive.writestr("surge-0.1.0.dist-info/entry_points.txt", entry_points)
    return path


def test_a_complete_wheel_has_no_problem(tmp_path):
    assert wheel_problems(write_wheel(tmp_path / "w.whl", EXPECTED), EXPECTED) == []


def test_a_missing_file_a_stray_file_and_a_missing_command_are_named(tmp_path):
    names = (EXPECTED - {"surge_ops/_build_info.py"}) | {"tests/test_x.py"}
    wheel = write_wheel(tmp_path / "w.whl", names, entry_points="[console_scripts]\n")
    problems = wheel_problems(wheel, EXPECTED)
    assert problems[:2] == ["missing surge_ops/_build_info.py", "unexpected tests/test_x.py"]
    assert len(problems) == 3 and ENTRY_POINT in problems[2]


def test_the_expected_files_are_the_packages_tracked_modules_and_the_build_info():
    files = package_files()
    assert {"surge/cli.py", "surge_ops/__init__.py", "surge_ops/_build_info.py"} <= files
    assert all(name.split("/")[0] in ("surge", "surge_ops") for name in files)
