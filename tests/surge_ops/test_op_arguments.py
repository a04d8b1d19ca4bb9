"""Bad arguments to every public op, by class (type, dtype, shape, range, device): each is refused with
an error (ValueError or TypeError, both InvalidArgument) that names the argument and shows the value,
before any backend runs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import surge_ops
from surge_ops import na2d, na2d_qknorm_rope, occlusion_edges, pgm_loss, proj_residual_mlp
from surge_ops._validation import InvalidArgument

META = torch.device("meta")


def na2d_args():
    q, k, v = (torch.randn(1, 7, 9, 2, 8) for _ in range(3))
    return dict(query=q, key=k, value=v, kernel_size=3)


def qknorm_args():
    heads, dim = 2, 8
    return dict(qkv=torch.randn(1, 7, 9, 3 * heads * dim), q_norm_weight=torch.ones(dim), q_norm_bias=torch.zeros(dim),
                k_norm_weight=torch.ones(dim), k_norm_bias=torch.zeros(dim), heads=heads, kernel_size=3)


def tail_args():
    C, hidden = 8, 16
    return dict(attn=torch.randn(3, C), x=torch.randn(3, C), proj_weight=torch.randn(C, C), proj_bias=torch.randn(C),
                fc1_weight=torch.randn(hidden, C), fc1_bias=torch.randn(hidden), fc2_weight=torch.randn(C, hidden),
                fc2_bias=torch.randn(C))


def pgm_args():
    pred = torch.rand(2, 4, 5, 3) + 1
    return dict(pred=pred, gt=torch.rand(2, 4, 5, 3) + 1, valid=torch.ones(2, 4, 5, dtype=torch.bool))


def edges_args():
    return dict(gt=torch.rand(1, 4, 5, 3) + 1, valid=torch.ones(1, 4, 5, dtype=torch.bool))


OPS = {
    "na2d": (na2d, na2d_args),
    "na2d_qknorm_rope": (na2d_qknorm_rope, qknorm_args),
    "proj_residual_mlp": (proj_residual_mlp, tail_args),
    "pgm_loss": (pgm_loss, pgm_args),
    "occlusion_edges": (occlusion_edges, edges_args),
}


def replace(key, make):
    """An override computed from the valid arguments (so tensors are fresh for every case)."""
    return lambda args: {key: make(args)}


# (op, class, override, error, message): the message names the argument and shows the value.
CASES = [
    # ---- na2d
    ("na2d", "type", replace("query", lambda a: a["query"].numpy()), TypeError, "query must be a torch.Tensor, got ndarray"),
    ("na2d", "type", {"kernel_size": 3.0}, TypeError, "kernel_size must be an int or a pair of ints, got 3.0"),
    ("na2d", "type", {"kernel_size": "3"}, TypeError, "kernel_size must be an int or a pair of ints, got '3'"),
    ("na2d", "type", {"dilation": 1.5}, TypeError, "dilation must be an int or a pair of ints, got 1.5"),
    ("na2d", "type", {"is_causal": 1}, TypeError, "is_causal must be a bool or a pair of bools, got 1"),
    ("na2d", "type", {"is_causal": "no"}, TypeError, "is_causal must be a bool or a pair of bools, got 'no'"),
    ("na2d", "type", {"scale": "0.1"}, TypeError, "scale must be a number, got '0.1'"),
    ("na2d", "type", {"scale": True}, TypeError, "scale must be a number, got True"),
    ("na2d", "type", {"backend": 3}, ValueError, "unknown backend=3"),
    ("na2d", "dtype", replace("query", lambda a: a["query"].long()), TypeError, "query must be a floating-point tensor, got dtype torch.int64"),
    ("na2d", "dtype", replace("value", lambda a: a["value"].double()), TypeError, "value must have query's dtype torch.float32, got torch.float64"),
    ("na2d", "shape", replace("query", lambda a: a["query"][0]), ValueError, r"query must be \[batch, X, Y, heads, head_dim\] \(5-D\), got shape \(7, 9, 2, 8\)"),
    ("na2d", "shape", replace("value", lambda a: a["value"][..., :1, :]), ValueError, r"value must match key \(1, 7, 9, 2, 8\) in batch, X, Y and heads, got shape \(1, 7, 9, 1, 8\)"),
    ("na2d", "shape", lambda a: {n: a[n][:, :6] for n in ("key", "value")}, ValueError, r"key must match query \(1, 7, 9, 2, 8\)"),
    ("na2d", "shape", replace("key", lambda a: a["key"][:, :6]), ValueError, r"key must match query \(1, 7, 9, 2, 8\) .*got shape \(1, 6, 9, 2, 8\)"),
    ("na2d", "shape", lambda a: {n: a[n][..., :0] for n in ("query", "key", "value")}, ValueError, r"query must have head_dim >= 1, got shape \(1, 7, 9, 2, 0\)"),
    ("na2d", "shape", lambda a: {n: a[n][..., :0, :] for n in ("query", "key", "value")}, ValueError, "query must have heads >= 1"),
    ("na2d", "shape", lambda a: {n: a[n][..., :0, :] for n in ("key", "value")}, ValueError, r"key must have heads >= 1, got shape \(1, 7, 9, 0, 8\)"),
    ("na2d", "shape", lambda a: {"query": torch.randn(1, 7, 9, 3, 8)}, ValueError, "key must have a number of heads that divides query's 3, got 2 heads"),
    ("na2d", "shape", {"kernel_size": (3, 3, 3)}, ValueError, r"kernel_size must be an int or a pair of ints, got \(3, 3, 3\)"),
    ("na2d", "range", {"kernel_size": 1}, ValueError, "kernel_size must be >= 2 on every axis, got 1"),
    ("na2d", "range", {"kernel_size": (3, -1)}, ValueError, r"kernel_size must be >= 2 on every axis, got \(3, -1\)"),
    ("na2d", "range", {"dilation": 0}, ValueError, "dilation must be >= 1 on every axis, got 0"),
    ("na2d", "range", {"kernel_size": 4, "dilation": 2}, ValueError, r"kernel_size \* dilation must fit the map's axis 0 of length 7, got 4 \* 2 = 8"),
    ("na2d", "range", {"scale": math.nan}, ValueError, "scale must be a finite number, got nan"),
    ("na2d", "range", {"scale": -math.inf}, ValueError, "scale must be a finite number, got -inf"),
    ("na2d", "device", replace("key", lambda a: a["key"].to(META)), ValueError, "key must be on query's device cpu, got meta"),
    # ---- na2d_qknorm_rope
    ("na2d_qknorm_rope", "type", replace("qkv", lambda a: a["qkv"].tolist()), TypeError, "qkv must be a torch.Tensor, got list"),
    ("na2d_qknorm_rope", "type", {"k_norm_bias": None}, TypeError, "k_norm_bias must be a torch.Tensor, got NoneType"),
    ("na2d_qknorm_rope", "type", {"heads": 2.0}, TypeError, "heads must be an int, got 2.0"),
    ("na2d_qknorm_rope", "type", {"heads": True}, TypeError, "heads must be an int, got True"),
    ("na2d_qknorm_rope", "type", {"rope": "no"}, TypeError, r"rope must be a bool \(true or false\), got 'no'"),
    ("na2d_qknorm_rope", "type", {"rope": 0}, TypeError, "rope must be a bool"),
    ("na2d_qknorm_rope", "type", {"eps": "1e-6"}, TypeError, "eps must be a number, got '1e-6'"),
    ("na2d_qknorm_rope", "type", {"scale": [0.1]}, TypeError, r"scale must be a number, got \[0.1\]"),
    ("na2d_qknorm_rope", "type", {"dilation": 1.0}, TypeError, "dilation must be an int or a pair of ints, got 1.0"),
    ("na2d_qknorm_rope", "type", {"backend": "fast"}, ValueError, "unknown backend='fast'"),
    ("na2d_qknorm_rope", "dtype", replace("qkv", lambda a: a["qkv"].int()), TypeError, "qkv must be a floating-point tensor, got dtype torch.int32"),
    ("na2d_qknorm_rope", "dtype", replace("q_norm_weight", lambda a: a["q_norm_weight"].long()), TypeError, "q_norm_weight must be a floating-point tensor"),
    ("na2d_qknorm_rope", "dtype", replace("k_norm_bias", lambda a: a["k_norm_bias"].double()), TypeError, r"k_norm_bias must not be float64 beside qkv of dtype torch.float32 .*, got torch.float64"),
    ("na2d_qknorm_rope", "shape", replace("qkv", lambda a: a["qkv"][None]), ValueError, r"qkv must be \[batch, X, Y, 3 \* heads \* head_dim\] \(4-D\), got shape \(1, 1, 7, 9, 48\)"),
    ("na2d_qknorm_rope", "shape", replace("qkv", lambda a: a["qkv"][..., :40]), ValueError, r"qkv must have a last dim divisible by 3 \* heads = 6, got shape \(1, 7, 9, 40\)"),
    ("na2d_qknorm_rope", "shape", lambda a: {"qkv": a["qkv"][..., :0], **{n: a[n][:0] for n in ("q_norm_weight", "q_norm_bias", "k_norm_weight", "k_norm_bias")}}, ValueError, "qkv must have head_dim = last dim / .3 \\* heads. >= 1"),
    ("na2d_qknorm_rope", "shape", lambda a: {"qkv": a["qkv"][..., :36], **{n: a[n][:6] for n in ("q_norm_weight", "q_norm_bias", "k_norm_weight", "k_norm_bias")}}, ValueError, "qkv must have a head_dim divisible by 4 for 2-D RoPE .or pass rope=False., got head_dim 6"),
    ("na2d_qknorm_rope", "shape", replace("k_norm_weight", lambda a: a["k_norm_weight"][:7]), ValueError, r"k_norm_weight must have shape \(8,\) \(the head dim\), got shape \(7,\)"),
    ("na2d_qknorm_rope", "range", {"eps": -1}, ValueError, "eps must be a finite number > 0, got -1"),
    ("na2d_qknorm_rope", "range", {"eps": 0.0}, ValueError, "eps must be a finite number > 0, got 0.0"),
    ("na2d_qknorm_rope", "range", {"eps": math.nan}, ValueError, "eps must be a finite number > 0, got nan"),
    ("na2d_qknorm_rope", "range", {"eps": math.inf}, ValueError, "eps must be a finite number > 0, got inf"),
    ("na2d_qknorm_rope", "range", {"heads": 0}, ValueError, "heads must be an int >= 1, got 0"),
    ("na2d_qknorm_rope", "range", {"kernel_size": 1}, ValueError, "kernel_size must be >= 2 on every axis"),
    ("na2d_qknorm_rope", "range", {"kernel_size": 9}, ValueError, r"kernel_size \* dilation must fit the map's axis 0 of length 7"),
    ("na2d_qknorm_rope", "range", {"scale": math.inf}, ValueError, "scale must be a finite number, got inf"),
    ("na2d_qknorm_rope", "device", replace("q_norm_bias", lambda a: a["q_norm_bias"].to(META)), ValueError, "q_norm_bias must be on qkv's device cpu, got meta"),
    # ---- proj_residual_mlp
    ("proj_residual_mlp", "type", replace("attn", lambda a: a["attn"].numpy()), TypeError, "attn must be a torch.Tensor, got ndarray"),
    ("proj_residual_mlp", "type", {"fc2_bias": 0.0}, TypeError, "fc2_bias must be a torch.Tensor, got float"),
    ("proj_residual_mlp", "type", {"backend": "cudnn"}, ValueError, "unknown backend='cudnn'"),
    ("proj_residual_mlp", "dtype", replace("x", lambda a: a["x"].long()), TypeError, "x must be a floating-point tensor, got dtype torch.int64"),
    ("proj_residual_mlp", "dtype", replace("fc1_weight", lambda a: a["fc1_weight"].bool()), TypeError, "fc1_weight must be a floating-point tensor"),
    ("proj_residual_mlp", "shape", replace("attn", lambda a: a["attn"][:2]), ValueError, r"attn and x must have one shape \[..., C\], got \(2, 8\) and \(3, 8\)"),
    ("proj_residual_mlp", "shape", lambda a: {"attn": a["attn"][0], "x": a["x"][0]}, ValueError, r"attn and x must have one shape \[..., C\], got \(8,\) and \(8,\)"),
    ("proj_residual_mlp", "shape", lambda a: {"attn": a["attn"][:, :0], "x": a["x"][:, :0]}, ValueError, r"x must have channels C >= 1, got shape \(3, 0\)"),
    ("proj_residual_mlp", "shape", replace("fc1_weight", lambda a: a["fc1_weight"][0]), ValueError, r"fc1_weight must be \[hidden, C = 8\] \(2-D\), got shape \(8,\)"),
    ("proj_residual_mlp", "shape", lambda a: {"fc1_weight": a["fc1_weight"][:0], "fc1_bias": a["fc1_bias"][:0], "fc2_weight": a["fc2_weight"][:, :0]}, ValueError, r"fc1_weight must have hidden = fc1_weight.shape\[0\] >= 1"),
    ("proj_residual_mlp", "shape", replace("proj_weight", lambda a: a["proj_weight"][:4]), ValueError, r"proj_weight must have shape \(8, 8\) .C = 8, hidden = fc1_weight.shape\[0\]., got \(4, 8\)"),
    ("proj_residual_mlp", "shape", replace("fc2_weight", lambda a: a["fc2_weight"].T), ValueError, r"fc2_weight must have shape \(8, 16\)"),
    ("proj_residual_mlp", "device", replace("fc1_bias", lambda a: a["fc1_bias"].to(META)), ValueError, "fc1_bias must be on x's device cpu, got meta"),
    ("proj_residual_mlp", "device", replace("attn", lambda a: a["attn"].to(META)), ValueError, "attn must be on x's device cpu, got meta"),
    # ---- pgm_loss
    ("pgm_loss", "type", replace("gt", lambda a: a["gt"].numpy()), TypeError, "gt must be a torch.Tensor, got ndarray"),
    ("pgm_loss", "type", {"valid": None}, TypeError, "valid must be a torch.Tensor, got NoneType"),
    ("pgm_loss", "type", {"eps": None}, TypeError, "eps must be a number, got None"),
    ("pgm_loss", "type", {"reduction": None}, ValueError, "reduction must be one of 'mean', 'none', got None"),
    ("pgm_loss", "dtype", replace("valid", lambda a: a["valid"].float()), TypeError, "valid must be a bool tensor, got dtype torch.float32"),
    ("pgm_loss", "dtype", replace("edge_mask", lambda a: a["valid"].int()), TypeError, "edge_mask must be a bool tensor, got dtype torch.int32"),
    ("pgm_loss", "shape", replace("valid", lambda a: a["valid"][:1]), ValueError, r"valid must be \[batch, H, W\] = \(2, 4, 5\), got \(1, 4, 5\)"),
    ("pgm_loss", "shape", replace("pred", lambda a: a["pred"][..., :2]), ValueError, r"pred must be a point map \[batch, H, W, 3\], got shape \(2, 4, 5, 2\)"),
    ("pgm_loss", "range", {"eps": -1e-6}, ValueError, "eps must be a finite number > 0, got -1e-06"),
    ("pgm_loss", "range", {"eps": math.nan}, ValueError, "eps must be a finite number > 0, got nan"),
    ("pgm_loss", "range", {"eps": math.inf}, ValueError, "eps must be a finite number > 0, got inf"),
    ("pgm_loss", "range", {"reduction": "sum"}, ValueError, "reduction must be one of 'mean', 'none', got 'sum'"),
    ("pgm_loss", "device", replace("valid", lambda a: a["valid"].to(META)), ValueError, "valid must be on pred's device cpu, got meta"),
    ("pgm_loss", "device", replace("gt", lambda a: a["gt"].to(META)), ValueError, "gt must be on pred's device cpu, got meta"),
    # ---- occlusion_edges
    ("occlusion_edges", "type", {"threshold": "1.04"}, TypeError, "threshold must be a number, got '1.04'"),
    ("occlusion_edges", "type", {"valid": np.ones((1, 4, 5), bool)}, TypeError, "valid must be a bool tensor, got bool"),
    ("occlusion_edges", "dtype", replace("gt", lambda a: a["gt"].long()), TypeError, "gt must be a floating-point tensor"),
    ("occlusion_edges", "shape", replace("gt", lambda a: a["gt"][..., :2]), ValueError, r"gt must be a point map \[B, H, W, 3\] or a depth map \[B, H, W\], got shape \(1, 4, 5, 2\)"),
    ("occlusion_edges", "shape", replace("valid", lambda a: a["valid"][:, :3]), ValueError, r"valid must be \[B, H, W\] = \(1, 4, 5\) on cpu, got \(1, 3, 5\) on cpu"),
    ("occlusion_edges", "range", {"threshold": 1.0}, ValueError, r"threshold must be a number in \(1, inf\), got 1.0"),
    ("occlusion_edges", "range", {"threshold": math.inf}, ValueError, r"threshold must be a number in \(1, inf\), got inf"),
    ("occlusion_edges", "range", {"threshold": math.nan}, ValueError, r"threshold must be a number in \(1, inf\), got nan"),
    ("occlusion_edges", "device", replace("valid", lambda a: a["valid"].to(META)), ValueError, "valid must be .* on cpu, got .* on meta"),
]


@pytest.mark.parametrize("op, kind, override, error, message", CASES,
                         ids=[f"{c[0]}-{c[1]}-{i}" for i, c in enumerate(CASES)])
def test_bad_argument_is_refused_by_name(op, kind, override, error, message):
    function, make_args = OPS[op]
    args = make_args()
    args.update(override(args) if callable(override) else override)
    with pytest.raises(error, match=message) as caught:
        function(**args)
    if "backend=" not in message:
        assert isinstance(caught.value, InvalidArgument)


# proj_residual_mlp has no scalar argument: nothing of it has a range.
NOT_APPLICABLE = {("proj_residual_mlp", "range")}


def test_every_class_is_covered_for_every_op():
    covered = {(op, kind) for op, kind, *_ in CASES}
    for op in OPS:
        for kind in ("type", "dtype", "shape", "range", "device"):
            assert (op, kind) in covered | NOT_APPLICABLE, (op, kind)


def test_valid_arguments_pass():
    """The baseline every case above changes one thing of."""
    for op, (function, make_args) in OPS.items():
        with torch.no_grad():
            out = function(**make_args())
        assert torch.is_tensor(out), op


def test_backends_takes_nothing_and_names_every_op():
    assert set(surge_ops.backends()) >= {"na2d", "na2d_qknorm_rope", "proj_residual_mlp", "pgm"}
