"""torch_flags sets a torch backend flag inside its block and restores it, also after an error; and no test
patches torch's backend flags with monkeypatch, which cannot restore them."""

import pathlib
import re

import pytest
import torch

from .torch_flags import torch_flags

ROOT = pathlib.Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("inside", [False, True])
def test_sets_the_flag_inside_and_restores_it_after(inside):
    matmul = torch.backends.cuda.matmul
    before = matmul.allow_tf32
    with torch_flags(matmul, allow_tf32=inside):
        assert matmul.allow_tf32 is inside
    assert matmul.allow_tf32 is before


def test_restores_every_flag_when_the_block_raises():
    before = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    with pytest.raises(RuntimeError, match="inside"):
        with torch_flags(torch.backends.cudnn, allow_tf32=not before[1]):
            with torch_flags(torch.backends.cuda.matmul, allow_tf32=not before[0]):
                raise RuntimeError("inside")
    assert (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32) == before


def test_no_test_monkeypatches_a_torch_backend_flag():
    patched = re.compile(r"monkeypatch\.(setattr|delattr)\(\s*['\"]?torch\.backends")
    offenders = [f"{path.relative_to(ROOT)}:{n}"
                 for folder in ("tests", "benchmarks") for path in sorted((ROOT / folder).rglob("*.py"))
                 for n, line in enumerate(path.read_text().splitlines(), 1) if patched.search(line)]
    assert not offenders, f"use tests/torch_flags.py's torch_flags instead of monkeypatch at {offenders}"
