"""What ``SurGe.infer`` (and ``surge infer``) accept: one checker per argument.

Each raises ``TypeError`` (wrong kind of value) or ``ValueError`` (right kind, outside what is
allowed) naming the argument, the value and what is allowed. They know nothing of the model beyond
the numbers passed in, so the CLI and other callers share them.
"""

from __future__ import annotations

import math
import numbers
import os
from typing import Any, Callable

import torch
from torch import Tensor, nn

from ..models.token_grid import decoder_levels, minimum_token_grid, token_grid  # noqa: F401 (re-exported)

MIN_IMAGE_SIDE = 2  # the camera is fitted to the output's pixel grid: a single pixel fixes no focal
AUTOCAST_DTYPES = (torch.bfloat16, torch.float16)
FOV_RANGE_DEGREES = (0.0, 180.0)  # open interval


def image_batch(image: Any) -> tuple[Tensor, bool]:
    """``image`` as [B, 3, H, W] and whether it came without the batch dim; uint8 or floating point only."""
    if not isinstance(image, Tensor):
        hint = " (convert it: torch.from_numpy(array).permute(2, 0, 1) for an H x W x 3 array)" if type(image).__module__ == "numpy" else ""
        raise TypeError(f"image must be a torch.Tensor [B, 3, H, W] or [3, H, W], got {type(image).__module__}.{type(image).__name__}{hint}")
    if image.dim() not in (3, 4) or image.shape[-3] != 3:
        raise ValueError(f"image must be RGB [B, 3, H, W] or [3, H, W], got shape {tuple(image.shape)}")
    if image.device.type == "meta":
        raise ValueError("image is on the meta device (a tensor without data): pass a CPU or CUDA tensor")
    if image.dtype != torch.uint8 and not image.is_floating_point():
        raise TypeError(f"image must be uint8 (0..255) or floating point (0..1), got dtype {image.dtype}")
    squeeze = image.dim() == 3
    batch = image[None] if squeeze else image
    if batch.shape[0] == 0:
        raise ValueError(f"image is an empty batch (shape {tuple(batch.shape)}): infer needs at least one image")
    image_size(*batch.shape[-2:])
    return batch, squeeze


def image_size(height: Any, width: Any) -> tuple[int, int]:
    if not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in (height, width)):
        raise TypeError(f"image height and width must be ints, got {height!r} x {width!r}")
    if min(height, width) < MIN_IMAGE_SIDE:
        raise ValueError(f"image is {height} x {width} pixels (height x width): each side must be >= {MIN_IMAGE_SIDE} "
                         "(the camera is fitted to the output's pixel grid)")
    return int(height), int(width)


def image_range(image: Tensor) -> None:
    """A floating-point image must lie in [0, 1] (no NaN or inf); uint8 always does (0..255 is scaled)."""
    if image.dtype == torch.uint8:
        return
    low, high = (v.item() for v in torch.aminmax(image.detach()))
    if not (0.0 <= low and high <= 1.0):  # also false for NaN
        raise ValueError(f"image values must be in [0, 1] for dtype {image.dtype} (or pass uint8 0..255), got min {low:g}, "
                         f"max {high:g}" + ("" if math.isfinite(low + high) else " (non-finite values)"))


def flag(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return value


def autocast_dtype(dtype: Any) -> torch.dtype | None:
    if dtype is not None and dtype not in AUTOCAST_DTYPES:
        raise ValueError(f"autocast_dtype must be None (fp32) or one of {list(AUTOCAST_DTYPES)}, got {dtype!r}")
    return dtype


def fov_x(value: Any, batch: int) -> Tensor | None:
    """None, or the horizontal field of view in degrees as a float64 tensor [batch]: a number, or a
    tensor of one value or one per image, each in the open interval (0, 180)."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (numbers.Real, Tensor)):
        raise TypeError(f"fov_x must be a number of degrees, a tensor of them, or None, got {type(value).__name__} {value!r}")
    fov = torch.as_tensor(value).detach().to("cpu", torch.float64)
    if fov.dim() > 1 or fov.numel() not in (1, batch):
        raise ValueError(f"fov_x must be one value or one per image ({batch}), got shape {tuple(fov.shape)}")
    low, high = FOV_RANGE_DEGREES
    bad = fov[~((fov > low) & (fov < high))]
    if bad.numel():
        raise ValueError(f"fov_x must be in ({low:g}, {high:g}) degrees, got {bad[0].item():g}")
    return fov.reshape(-1).expand(batch)


def num_tokens(value: Any, token_range: tuple[int, int]) -> int:
    """An int budget, or ``"min"``/``"max"`` of the model's ``num_tokens_range``."""
    if isinstance(value, str):
        if value not in ("min", "max"):
            raise ValueError(f"num_tokens must be an int, 'min' or 'max', got {value!r}")
        return int(token_range[0 if value == "min" else 1])
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"num_tokens must be an int, 'min' or 'max', got {type(value).__name__} {value!r}")
    if value < 1:
        raise ValueError(f"num_tokens must be >= 1, got {value}")
    return int(value)


# ---------------------------------------------------------------------------------- token budget


def smallest_budget(min_grid: tuple[int, int], aspect_ratio: float) -> int:
    """The least ``n`` whose ``token_grid(n, aspect_ratio)`` is at least ``min_grid`` on both axes."""
    rows, cols = min_grid
    n = max(1, math.floor(max(rows**2 * aspect_ratio, cols**2 / aspect_ratio)) - 2)
    while any(g < m for g, m in zip(token_grid(n, aspect_ratio), min_grid)):
        n += 1
    return n


def activation_elements_per_token(modules: nn.Module) -> int:
    """Elements that one token of the largest Linear / 1x1-conv-like layer of ``modules`` holds at once
    (its input and its output): a lower bound on what running that layer on a token needs."""
    widest = 0
    for module in modules.modules():
        if isinstance(module, nn.Linear):
            widest = max(widest, module.in_features + module.out_features)
        elif isinstance(module, nn.modules.conv._ConvNd):
            widest = max(widest, module.in_channels + module.out_channels)
    return widest


def memory_bytes(device: torch.device) -> int:
    """The memory ``device`` has (CUDA: the card's total; CPU: physical RAM); 0 when unknown."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_properties(device).total_memory
    if device.type != "cpu":
        return 0
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 0


def needed_bytes(stage_widths: list[int], rows: int, cols: int, batch: int, element_size: int, image_pixels: int) -> int:
    """A lower bound on what one infer call allocates: the largest stage's widest layer on all of that
    stage's tokens (stage l has ``rows 2^l x cols 2^l`` tokens; ``stage_widths[l]`` elements a token,
    the encoder's at level 0), and the output geometry at the image size (fp32 points + their fp64
    reprojection)."""
    decoder = max(w * rows * cols * 4**level for level, w in enumerate(stage_widths)) * element_size
    return batch * (decoder + image_pixels * 3 * (4 + 8))


def largest_budget(fits) -> int:
    """The largest ``n`` with ``fits(n)`` (``fits`` monotone: true up to some n, false after); 0 if none."""
    if not fits(1):
        return 0
    low, high = 1, 2
    while fits(high):
        low, high = high, high * 2
        if high > 2**48:
            return low
    while high - low > 1:
        middle = (low + high) // 2
        low, high = (middle, high) if fits(middle) else (low, middle)
    return low


def budget_in_range(budget: int, token_range: tuple[int, int], needed: Callable[[int], int], size: tuple[int, int]) -> None:
    """ValueError for a budget above the model's ``num_tokens_range``, with what it would cost: ``needed(n)``
    is the lower bound of the memory a budget takes (:func:`needed_bytes`). Stage l of the decoder holds
    ``4^l`` times the encoder's tokens, so memory grows with the budget at a rate that the device's total
    (what the memory check knows) says little about: a budget far above the range passed that check and
    then ended in the allocator instead of in a message."""
    low, high = (int(v) for v in token_range)
    if budget <= high:
        return
    raise ValueError(f"num_tokens={budget} is above the model's num_tokens_range {low}..{high}: num_tokens must be <= "
                     f"{high} ('max'). For a {size[0]} x {size[1]} image it would take at least "
                     f"{format_bytes(needed(budget))} of activations, against {format_bytes(needed(high))} at {high}")


def format_bytes(count: int) -> str:
    for unit, scale in (("PiB", 2**50), ("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if count >= scale:
            value = count / scale
            return f"{value:,.0f} {unit}" if value >= 1000 else f"{value:.3g} {unit}"
    return f"{count} bytes"


def check_token_grid(rows: int, cols: int, min_grid: tuple[int, int], budget: int, grid_aspect: float,
                     size: tuple[int, int], fits: Callable[[int], bool] | None,
                     token_range: tuple[int, int] | None = None) -> None:
    """ValueError naming the allowed budgets when the grid (sized for ``grid_aspect``, the image's
    aspect ratio or its bucket's) is smaller than the decoder's window, or ``fits(budget)`` (does a
    budget fit in memory; None: unknown) is false. The range is only searched for the message, and
    capped at ``token_range``'s high end (``infer``'s ceiling, :func:`budget_in_range`) where given."""
    too_small = rows < min_grid[0] or cols < min_grid[1]
    too_large = fits is not None and not fits(budget)
    if not (too_small or too_large):
        return
    smallest = smallest_budget(min_grid, grid_aspect)
    by_memory = largest_budget(fits) if fits is not None else None
    ceiling = int(token_range[1]) if token_range is not None else None
    bounds = [b for b in (by_memory, ceiling) if b is not None]
    largest = min(bounds) if bounds else None
    allowed = f"in {smallest}..{largest}" if largest is not None else f">= {smallest}"
    image_aspect = size[1] / size[0]
    where = f"a {size[0]} x {size[1]} image (aspect ratio {image_aspect:.3g}"
    where += f", token grid for its bucket {grid_aspect:.3g})" if grid_aspect != image_aspect else ")"
    if by_memory is not None and smallest > by_memory:
        raise ValueError(f"{where} needs more memory than this device has even at the smallest num_tokens that holds "
                         f"the decoder's {min_grid[0]} x {min_grid[1]} window ({smallest}; memory allows up to {by_memory})")
    if ceiling is not None and smallest > ceiling:
        raise ValueError(f"num_tokens={budget} gives a {rows} x {cols} token grid for {where}; the decoder needs at least "
                         f"{min_grid[0]} x {min_grid[1]}, which takes num_tokens >= {smallest}, above the model's "
                         f"num_tokens_range {token_range[0]}..{ceiling}: the image is too elongated for this model "
                         "(crop it nearer to square)")
    if too_small:
        raise ValueError(f"num_tokens={budget} gives a {rows} x {cols} token grid for {where}; the decoder needs at least "
                         f"{min_grid[0]} x {min_grid[1]}: num_tokens must be {allowed} for this image")
    raise ValueError(f"num_tokens={budget} needs more memory than this device has for {where} (a lower bound of the "
                     f"activations exceeds it): num_tokens must be {allowed} for this image")
