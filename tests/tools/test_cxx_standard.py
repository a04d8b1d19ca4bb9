"""The C++ standard chosen from torch's headers: torch 2.13.0's and 2.14.1's guards (copied verbatim under
headers/), the installed torch's, and the compiler as the judge of what each standard defines."""

from __future__ import annotations

import pathlib
import shutil
import subprocess
import sysconfig

import pytest

from tools.cxx_standard import (STANDARD_VALUES, compiler_refusal, required_standard, standard_for,
                                torch_include_dirs)

HEADERS = pathlib.Path(__file__).parent / "headers"
CXX = shutil.which("c++") or shutil.which("g++")
needs_cxx = pytest.mark.skipif(CXX is None, reason="no C++ compiler on PATH")


def preprocess(include_dirs: list[str], standard: str, header: str = "ATen/ATen.h") -> subprocess.CompletedProcess:
    """The compiler's own verdict on the header's guard under ``-std=standard``."""
    includes = [f"-I{d}" for d in include_dirs]
    return subprocess.run([CXX, f"-std={standard}", "-Wfatal-errors", "-E", "-x", "c++", *includes, "-o", "-", "-"],
                          input=f"#include <{header}>\n", capture_output=True, text=True)


def previous(standard: str) -> str:
    names = list(STANDARD_VALUES)
    return names[names.index(standard) - 1]


@pytest.mark.parametrize("torch_version, expected", [("2.13.0", "c++17"), ("2.14.1", "c++20")])
def test_the_standard_of_torch_releases(torch_version, expected):
    assert required_standard([str(HEADERS / f"torch-{torch_version}")]) == expected


@needs_cxx
@pytest.mark.parametrize("torch_version", ["2.13.0", "2.14.1"])
def test_the_chosen_standard_passes_the_guard_and_the_one_before_does_not(torch_version):
    include = [str(HEADERS / f"torch-{torch_version}")]
    standard = required_standard(include)
    assert preprocess(include, standard).returncode == 0
    refused = preprocess(include, previous(standard))
    assert refused.returncode != 0 and "or later compatible compiler is required" in refused.stderr


def test_the_newest_guard_of_all_headers_wins_and_feature_tests_do_not_count(tmp_path):
    (tmp_path / "ATen").mkdir()
    (tmp_path / "torch").mkdir()
    (tmp_path / "ATen" / "ATen.h").write_text(
        "#if __cplusplus < 201703L\n#error C++17 or later\n#endif\n"
        "#if __cplusplus < 202302L\n#define NO_CXX23_FEATURES\n#endif\n")
    assert required_standard([str(tmp_path)]) == "c++17"
    (tmp_path / "torch" / "all.h").write_text("#if !defined(_MSC_VER) && __cplusplus < 202002L\n  #  error C++20\n#endif\n")
    assert required_standard([str(tmp_path)]) == "c++20"


def test_headers_without_a_guard_leave_the_choice_to_torch(tmp_path):
    (tmp_path / "ATen").mkdir()
    (tmp_path / "ATen" / "ATen.h").write_text("#pragma once\n#include <c10/core/Device.h>\n")
    assert required_standard([str(tmp_path)]) is None
    assert required_standard([str(tmp_path / "missing")]) is None


@pytest.mark.parametrize("value, standard", [(201103, "c++11"), (201703, "c++17"), (201709, "c++20"),
                                             (202002, "c++20"), (202100, "c++23")])
def test_a_guard_value_names_the_oldest_standard_that_meets_it(value, standard):
    assert standard_for(value) == standard


def test_a_guard_newer_than_every_known_standard_is_an_error():
    with pytest.raises(ValueError, match="202600"):
        standard_for(202600)


@needs_cxx
def test_compiler_refusal_is_none_when_accepted_and_the_error_line_when_not():
    assert compiler_refusal([CXX], "c++17") is None
    refusal = compiler_refusal([CXX], "c++42")
    assert refusal is not None and refusal.startswith(f"{CXX} -std=c++42: ") and "c++42" in refusal.split(": ", 1)[1]
    assert "\n" not in refusal


def test_compiler_refusal_names_a_compiler_that_cannot_run(tmp_path):
    missing = str(tmp_path / "no-such-compiler")
    assert compiler_refusal([missing], "c++17").startswith(f"{missing} could not be run")


@pytest.mark.slow  # preprocesses all of ATen (about 2 s of CPU)
@needs_cxx
def test_the_installed_torch_compiles_with_its_standard_and_not_the_one_before():
    include = [*torch_include_dirs(), sysconfig.get_paths()["include"]]
    standard = required_standard(include)
    assert standard is not None
    accepted = preprocess(include, standard)
    assert accepted.returncode == 0, accepted.stderr[-2000:]
    assert "or later compatible compiler is required" in preprocess(include, previous(standard)).stderr
