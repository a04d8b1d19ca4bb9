"""Where an eager decoder's time must go: a per-operation roofline, computed without a GPU.

Runs one forward of NAD or ConvStack-L on the meta device under a dispatch mode that sees every aten
operation (and the fused attention custom op), and gives each one the time it needs at least on a
card: ``max(bytes / copy bandwidth, FLOPs / matmul rate)``, where bytes are its inputs read once plus
its outputs written once. Summed per kind of operation (matmul, convolution, attention, elementwise
and normalisation, copies, ...), this is the floor of *eager* execution -- each op a kernel that
round-trips its tensors through memory -- which the measured eager time of ``bench_decoder.py`` can
be read against. The number of operations that launch kernels is printed too: with ~5-10 us of
host time each, it is the floor of host time per forward. It also prints the peak of the bytes held by
the tensors the forward creates (weights and inputs excluded; no allocator rounding or library
workspaces), the part of ``bench_decoder.py``'s peak memory that the decoder's structure decides.

The rates default to those measured on an NVIDIA H100 80GB HBM3 by ``bench_decoder.py`` (copy
2981 GB/s; dense matmul 782 TFLOP/s bf16, 408 tf32, 51.3 fp32); pass ``--ceilings RESULT.json`` to
take another card's. The bf16 policy is modelled by a bf16 model (autocast keeps a few ops in fp32:
a small underestimate of their bytes).

Examples:
  python benchmarks/roofline.py                                   # NAD and ConvStack-L, 512 px, bf16
  python benchmarks/roofline.py --size 512 --batch 8 --policy tf32
  python benchmarks/roofline.py --block-tail        # NAD blocks ending in the fused proj + MLP op
  python benchmarks/roofline.py --fused-block       # each NAD block one nad_block kernel where it applies,
                                                    # and the fused block's floor per stage
  python benchmarks/roofline.py --training          # and what a training forward keeps for the backward
  python benchmarks/roofline.py --ceilings benchmarks/results/decoder_<card>_<date>.json
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import pathlib
import sys
import warnings
import weakref
from typing import Callable

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from benchmarks import bench_decoder as bench  # noqa: E402
from surge.models.nad import FUSED_BLOCK_MAX_WIDTH  # noqa: E402

H100_CEILINGS = {"copy_gbs": 2981.4, "bfloat16_tflops": 782.4, "tf32_tflops": 408.1, "float32_tflops": 51.3}
POLICY_DTYPES = {"bf16": (torch.bfloat16, "bfloat16_tflops"), "tf32": (torch.float32, "tf32_tflops"),
                 "fp32-strict": (torch.float32, "float32_tflops")}
# Operations that launch no kernel (views, metadata).
NO_KERNEL = {"view", "_unsafe_view", "reshape", "permute", "transpose", "t", "expand", "unsqueeze", "squeeze",
             "select", "slice", "split", "split_with_sizes", "unbind", "alias", "detach", "as_strided",
             "empty", "empty_strided", "new_empty", "lift_fresh", "dropout"}  # dropout: identity in eval
KINDS = (("fused block", ("nad_block",)),
         ("block tail (fused)", ("proj_residual_mlp",)),
         ("matmul", ("mm", "addmm", "bmm", "baddbmm", "linear")),
         ("convolution", ("conv",)),
         ("attention", ("na2d",)),
         ("normalisation", ("norm", "native_layer_norm", "native_group_norm")),
         ("copy / cast", ("copy", "_to_copy", "clone", "contiguous", "cat", "stack")),
         ("elementwise", ("add", "mul", "sub", "div", "gelu", "silu", "relu", "exp", "sigmoid", "tanh", "where",
                          "pow", "neg", "clamp", "rsqrt", "fill", "zeros", "ones", "full")))


def kind_of(name: str) -> str:
    for kind, keys in KINDS:
        if any(key in name for key in keys):
            return kind
    return "other"


def flops_of(name: str, args, out) -> int:
    """2 MACs per multiply-add of the matmul and convolution ops; 4 N k^2 D heads for the attention
    custom ops (fused core or na2d) and the three Linears of the fused block tail, whose insides no
    counter sees."""
    if name == "linear":
        x, weight = args[0], args[1]
        return 2 * x.numel() * weight.shape[0]
    if name in ("mm", "addmm", "_addmm_activation"):  # the last: a Linear + ReLU as one GEMM (layers.linear_relu)
        a, b = args[1:3] if name == "_addmm_activation" else args[-2:]
        return 2 * a.shape[0] * a.shape[1] * b.shape[1]
    if name == "conv2d":
        weight = args[1]
        return 2 * out.numel() * weight[0].numel()
    if name == "conv_transpose2d":
        x, weight = args[0], args[1]
        return 2 * x.numel() * weight[0].numel()
    if name == "na2d_qknorm_rope_forward":
        qkv, kernel_size = args[0], args[6]
        b, x, y, c = qkv.shape
        return 4 * b * x * y * kernel_size[0] * kernel_size[1] * (c // 3)
    if name == "na2d_forward":
        q, kernel_size = args[0], args[3]
        return 4 * q.numel() * kernel_size[0] * kernel_size[1]
    if name == "proj_residual_mlp_forward":
        attn, fc1_weight = args[0], args[4]
        return 2 * attn.numel() * (attn.shape[-1] + 2 * fc1_weight.shape[0])
    if name == "nad_block_forward":
        x, kernel_size = args[0], args[14]
        b, sx, sy, c = x.shape
        return b * fused_block_flops(sx, sy, c, args[9].shape[0], kernel_size)["flops"]
    return 0


# The fused block kernel's query tile (surge_ops/nad_block/triton_kernels.py): the halo it recomputes
# k and v for depends on it.
FUSED_TILE = (8, 8)


def halo_tokens(side_x: int, side_y: int, kernel: int, tile=FUSED_TILE) -> int:
    """Tokens whose k and v the fused kernel computes for one image: the sum over its query tiles of
    their halos (each the union of the tile's windows; windows shift inward at the borders)."""
    def axis(length: int, t: int) -> int:
        start_of = lambda i: min(max(i - kernel // 2, 0), length - kernel)  # noqa: E731
        return sum(start_of(min(s + t, length) - 1) + kernel - start_of(s) for s in range(0, length, t))

    return axis(side_x, tile[0]) * axis(side_y, tile[1])


def fused_block_flops(side_x: int, side_y: int, width: int, hidden: int, kernel_size) -> dict[str, int]:
    """FLOPs of one fused NAD block on one image: ``flops`` counts the Linears, the recomputed key/value
    halo and the attention's k^2 products a query needs; ``kernel_flops`` also the masked products of
    the kernel's dense tile x halo scores (what the tensor cores really do)."""
    k = kernel_size[0] if isinstance(kernel_size, (list, tuple)) else kernel_size
    tokens, halo = side_x * side_y, halo_tokens(side_x, side_y, k)
    linears = tokens * (2 * width * width + 2 * width * width + 4 * width * hidden) + halo * 4 * width * width
    useful_attention = 4 * tokens * k * k * width
    tiles = -(-side_x // FUSED_TILE[0]) * -(-side_y // FUSED_TILE[1])
    dense_attention = 4 * FUSED_TILE[0] * FUSED_TILE[1] * width * halo  # every tile query against its halo
    return {"flops": linears + useful_attention, "kernel_flops": linears + dense_attention,
            "halo_tokens": halo, "tiles": tiles}


def fused_block_cost(side: int, width: int, head_dim: int, kernel: int, element: int, batch: int = 1,
                     backward: bool = False) -> dict[str, float]:
    """The fused block's floor counts for a ``side x side`` map of ``width`` channels (MLP ratio 4).

    Forward: x read once, the output written once, the weights read once; FLOPs as
    :func:`fused_block_flops`. Forward + backward (the op recomputes the block in its backward through
    the split ops): x and the incoming gradient read, d x written, the weights read and their
    gradients written; the forward's FLOPs, once more for the recompute, and twice the split block's
    forward FLOPs for the backward itself."""
    hidden = 4 * width
    tokens = batch * side * side
    weights = 3 * width * width + 3 * width + 4 * head_dim + width * width + width + 2 * width * hidden + hidden + width
    counts = fused_block_flops(side, side, width, hidden, kernel)
    flops = batch * counts["flops"]
    bytes_moved = (2 * tokens * width + weights) * element
    if backward:
        split_forward = tokens * (8 * width * width + 4 * width * hidden + 4 * kernel * kernel * width)
        flops, bytes_moved = flops + 3 * split_forward, (3 * tokens * width + 2 * weights) * element
    return {"bytes": bytes_moved, "flops": flops, "kernel_flops": batch * counts["kernel_flops"]}


# The parts of a decoder a per-part table reports, each stage's in this order (both decoders' stages
# have them; what a stage lacks is left out).
PART_ROLES = ("input_projection", "blocks", "output_projection", "upsample")
OUTSIDE_PARTS = "outside the stages (UV, output remap)"


def decoder_parts(model: torch.nn.Module) -> dict[torch.nn.Module, str]:
    """Each stage's input projection, blocks, output projection and upsampling, labelled
    ``"stage <l> <role>"``, inside the stage itself (``"stage <l> rest"``: the sum of the projected
    feature into the running map, layout changes)."""
    decoder = getattr(model, "decoder", model)
    parts = {}
    for level, stage in enumerate(decoder.stages, 1):
        parts[stage] = f"stage {level} rest"
        for role in PART_ROLES:
            module = getattr(stage, role, None)
            if not isinstance(module, torch.nn.Module) or isinstance(module, torch.nn.Identity):
                continue
            # a stage runs its blocks one by one (not through the Sequential's forward)
            for part in (module.children() if role == "blocks" else [module]):
                parts[part] = f"stage {level} {role.replace('_', ' ')}"
    return parts


@contextlib.contextmanager
def entering_parts(model: torch.nn.Module, enter: Callable[[str], None], leave: Callable[[str], None]):
    """Within the block, ``enter(label)`` runs as each part's forward starts and ``leave(label)`` as it ends."""
    handles = []
    for module, label in decoder_parts(model).items():
        handles.append(module.register_forward_pre_hook(lambda _m, _a, label=label: enter(label)))
        handles.append(module.register_forward_hook(lambda _m, _a, _o, label=label: leave(label)))
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()


class OpRecorder(TorchDispatchMode):
    """Records (op name, bytes read + written, FLOPs) of every operation that runs, and the peak of
    the bytes held by tensors created under it (``peak_bytes``: a storage counts from the op that
    creates it until its last view dies, as a caching allocator would see it, less its rounding).
    ``parts[i]`` is the decoder part (:func:`decoder_parts`) that ran ``ops[i]``, where the forward
    ran under :func:`entering_parts` with this recorder's ``enter`` / ``leave``."""

    def __init__(self):
        super().__init__()
        self.ops: list[tuple[str, int, int]] = []
        self.parts: list[str] = []
        self.part = OUTSIDE_PARTS
        self._enclosing: list[str] = []
        self.live_bytes = self.peak_bytes = 0
        self._live: set[int] = set()

    def _track(self, tensors) -> None:
        for t in tensors:
            storage = t.untyped_storage()
            key = storage._cdata
            if key in self._live:
                continue
            self._live.add(key)
            self.live_bytes += storage.nbytes()
            weakref.finalize(storage, self._release, key, storage.nbytes())
        self.peak_bytes = max(self.peak_bytes, self.live_bytes)

    def _release(self, key: int, nbytes: int) -> None:
        self._live.discard(key)
        self.live_bytes -= nbytes

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        name = func.overloadpacket.__name__ if hasattr(func, "overloadpacket") else str(func)
        tensors_out = [t for t in tree_flatten(out)[0] if isinstance(t, torch.Tensor)]
        self._track(tensors_out)
        if name in NO_KERNEL or (name == "contiguous" and args[0].is_contiguous()):
            return out
        tensors_in = [t for t in tree_flatten((args, kwargs))[0] if isinstance(t, torch.Tensor)]
        moved = sum(t.numel() * t.element_size() for t in tensors_in + tensors_out)
        self.ops.append((name, moved, flops_of(name, args, out)))
        self.parts.append(self.part)
        return out

    def enter(self, label: str) -> None:
        self._enclosing.append(self.part)
        self.part = label

    def leave(self, label: str) -> None:
        self.part = self._enclosing.pop()


def record(decoder: str, size: int, batch: int, dtype: torch.dtype, scale: bench.Scale,
           block_tail: bool = False, fused_block: int = 0) -> list[tuple[str, int, int]]:
    """The ops of one forward; ``block_tail``: the NAD's blocks end in the fused proj_residual_mlp;
    ``fused_block``: blocks up to that many channels are one nad_block op (0: none)."""
    return run_recorded(decoder, size, batch, dtype, scale, block_tail, fused_block).ops


def meta_decoder(decoder: str, size: int, batch: int, dtype: torch.dtype, scale: bench.Scale,
                 block_tail: bool, fused_block: int = 0) -> tuple[torch.nn.Module, list[torch.Tensor]]:
    """The decoder (eval mode) and its input features for a ``size`` px output, on the meta device.
    With ``fused_block`` (a width, the model's default is ``FUSED_BLOCK_MAX_WIDTH``) the NAD's blocks
    up to that many channels are one nad_block op each, charged as the one-kernel block (x read,
    output written), and wider ones the per-op path with the fused tail."""
    with torch.device("meta"):
        torch.manual_seed(0)
        model = bench.Head(bench.build_decoder(decoder, scale)).to(dtype).eval()
        bench.set_attention(model, bench.Attention(fused=True, backend=None, tail=block_tail or fused_block > 0))
        if hasattr(model.decoder, "set_fused_block"):
            # the meta device is not a GPU: a named backend runs the op (its fake) all the same; the model's
            # own rule leaves blocks wider than max_width to the per-op path
            model.decoder.set_fused_block(fused=fused_block > 0, backend="split", max_width=fused_block or None)
        grid = size // bench.UPSAMPLING
        features = [f.to(dtype) for f in bench.decoder_inputs(batch, grid, scale, torch.device("meta"))]
    return model, features


def run_recorded(decoder: str, size: int, batch: int, dtype: torch.dtype, scale: bench.Scale,
                 block_tail: bool = False, fused_block: int = 0) -> OpRecorder:
    """One forward under an OpRecorder (its ops and its peak of bytes created during the forward)."""
    model, features = meta_decoder(decoder, size, batch, dtype, scale, block_tail, fused_block)
    recorder = OpRecorder()
    with torch.inference_mode(), recorder, entering_parts(model, recorder.enter, recorder.leave), \
            warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model(features)
    return recorder


CHECKPOINTED_INPUTS = "checkpointed block inputs"


def saved_for_backward(decoder: str, size: int, batch: int, dtype: torch.dtype, scale: bench.Scale,
                       block_tail: bool = False, grad_checkpointing: bool = False, fused_block: int = 0) -> dict[str, int]:
    """Bytes autograd keeps from one training forward for the backward, by the kind of module (its
    class) that saved them; a storage saved twice (a Linear's output that the next Linear also saves)
    counts once, for the module that saved it first; weights and input features are left out. This is
    what a training step holds at its peak beyond weights, gradients, optimizer state, inputs and the
    backward's own temporaries. With ``grad_checkpointing`` a block keeps only its inputs (counted as
    ``CHECKPOINTED_INPUTS``); what it saves inside is recomputed in the backward. ``fused_block``: as
    :func:`meta_decoder`; a fused block saves its input (and its weights, not counted)."""
    model, features = meta_decoder(decoder, size, batch, dtype, scale, block_tail, fused_block)
    if hasattr(model.decoder, "set_block_tail"):
        model.decoder.set_block_tail(fused=block_tail)  # the blocks left unfused run as NAD runs them
    model.train()
    model.decoder.set_grad_checkpointing(grad_checkpointing)
    # torch.utils.checkpoint saves a block's inputs while its stage is the innermost running module
    stage_kinds = {type(stage).__name__ for stage in model.decoder.stages} if grad_checkpointing else set()
    running = ["(outside any module)"]
    saved: dict[str, int] = collections.Counter()
    # weights and the input features are held anyway: not counted
    storages = {t.untyped_storage()._cdata for t in [*model.parameters(), *features]}

    def count(tensor, owner: str):
        storage = tensor.untyped_storage()
        if storage._cdata not in storages:
            storages.add(storage._cdata)
            saved[owner] += storage.nbytes()

    handles = [h for m in model.modules() for h in (
        m.register_forward_pre_hook(lambda module, args: running.append(type(module).__name__)),
        m.register_forward_hook(lambda module, args, out: running.pop() and None))]

    def pack(tensor):
        count(tensor, CHECKPOINTED_INPUTS if running[-1] in stage_kinds else running[-1])
        return tensor

    try:
        # under a dispatch mode the ops take their custom-op path, whose fake kernels run on meta tensors
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor), OpRecorder(), \
                warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model(features)
    finally:
        for handle in handles:
            handle.remove()
    return dict(sorted(saved.items(), key=lambda item: -item[1]))


def summarise(ops, ceilings: dict, rate_key: str) -> list[dict]:
    bandwidth, rate = ceilings["copy_gbs"] * 1e9, ceilings[rate_key] * 1e12
    by_kind: dict[str, dict] = collections.defaultdict(lambda: {"ops": 0, "gb": 0.0, "gflop": 0.0, "floor_ms": 0.0})
    for name, moved, flops in ops:
        row = by_kind[kind_of(name)]
        row["ops"] += 1
        row["gb"] += moved / 1e9
        row["gflop"] += flops / 1e9
        row["floor_ms"] += max(moved / bandwidth, flops / rate) * 1e3
    total = sum(r["floor_ms"] for r in by_kind.values()) or 1.0
    rows = [{"kind": kind, **r, "share": r["floor_ms"] / total} for kind, r in by_kind.items()]
    return sorted(rows, key=lambda r: -r["floor_ms"])


def by_part(ops, parts: list[str], ceilings: dict, rate_key: str) -> list[dict]:
    """The floor of each decoder part (the ops it ran, each a kernel that reads its inputs and writes
    its outputs once), in the order the forward first reached them."""
    bandwidth, rate = ceilings["copy_gbs"] * 1e9, ceilings[rate_key] * 1e12
    rows: dict[str, dict] = {}
    for (name, moved, flops), part in zip(ops, parts):
        row = rows.setdefault(part, {"part": part, "ops": 0, "gb": 0.0, "gflop": 0.0, "floor_ms": 0.0})
        row["ops"] += 1
        row["gb"] += moved / 1e9
        row["gflop"] += flops / 1e9
        row["floor_ms"] += max(moved / bandwidth, flops / rate) * 1e3
    return list(rows.values())


def part_floors(decoder: str, size: int, batch: int, policy: str, scale: bench.Scale, ceilings: dict,
                block_tail: bool = False, fused_block: int = 0) -> list[dict]:
    """:func:`by_part` of one forward: what ``bench_decoder.py --by-part`` measures each part against."""
    dtype, rate_key = POLICY_DTYPES[policy]
    recorder = run_recorded(decoder, size, batch, dtype, scale, block_tail, fused_block)
    return by_part(recorder.ops, recorder.parts, ceilings, rate_key)


def fused_block_stages(size: int, batch: int, dtype: torch.dtype, ceilings: dict, rate_key: str,
                       head_dim: int = 64, kernel: int = 9) -> list[dict]:
    """The fused block's floor at each NAD stage of a ``size`` px output (widths 1024 ... 64), and the
    time its tensor cores need for the dense tile x halo scores it really computes."""
    bandwidth, rate = ceilings["copy_gbs"] * 1e9, ceilings[rate_key] * 1e12
    element = torch.empty((), dtype=dtype).element_size()
    rows = []
    print(f"\nfused NAD block (one kernel, 8 x 8 query tiles) per stage, batch {batch}: its floor "
          "(x read + output written once; FLOPs incl. the recomputed k/v halo)")
    print(f"{'stage':>12s} {'MB':>8s} {'GFLOP':>8s} {'bytes ms':>9s} {'FLOP ms':>9s} {'floor ms':>9s} {'dense ms':>9s}")
    for level, width in enumerate((1024, 512, 256, 128, 64)):
        side = size // bench.UPSAMPLING * 2**level
        cost = fused_block_cost(side, width, head_dim, kernel, element, batch)
        row = {"stage": f"{side}^2x{width}", "mb": cost["bytes"] / 1e6, "gflop": cost["flops"] / 1e9,
               "bytes_ms": cost["bytes"] / bandwidth * 1e3, "flops_ms": cost["flops"] / rate * 1e3,
               "dense_ms": cost["kernel_flops"] / rate * 1e3}
        row["floor_ms"] = max(row["bytes_ms"], row["flops_ms"])
        rows.append(row)
        print(f"{row['stage']:>12s} {row['mb']:8.1f} {row['gflop']:8.2f} {row['bytes_ms']:9.4f} {row['flops_ms']:9.4f} "
              f"{row['floor_ms']:9.4f} {row['dense_ms']:9.4f}")
    return rows


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--decoders", nargs="+", default=list(bench.DECODERS), choices=bench.DECODERS)
    parser.add_argument("--size", type=int, default=512, help="output side in px (a multiple of 16)")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--policy", default="bf16", choices=list(POLICY_DTYPES))
    parser.add_argument("--scale", default="paper", choices=list(bench.SCALES))
    parser.add_argument("--block-tail", action="store_true",
                        help="the NAD's blocks end in the fused proj + residual + MLP + residual op "
                             "(surge_ops.proj_residual_mlp: one read of attn and x, one write)")
    parser.add_argument("--fused-block", type=int, nargs="?", const=FUSED_BLOCK_MAX_WIDTH, default=0, metavar="MAX_WIDTH",
                        help="NAD blocks up to MAX_WIDTH channels (default: the model's, "
                             f"{FUSED_BLOCK_MAX_WIDTH}) run as one surge_ops.nad_block op (x read, output written), "
                             "wider ones the split ops; also prints the fused block's floor per stage and, with "
                             "--training, counts what the fused blocks keep")
    parser.add_argument("--training", action="store_true",
                        help="also print the bytes a training forward saves for the backward, by module kind, "
                             "without and with gradient checkpointing")
    parser.add_argument("--by-part", action="store_true",
                        help="also print each decoder part's floor (every stage's input projection, blocks, output "
                             "projection and upsampling), what bench_decoder.py --by-part measures against")
    parser.add_argument("--ceilings", type=pathlib.Path, default=None, metavar="RESULT.json",
                        help="a bench_decoder.py result whose measured ceilings to use (default: the H100's)")
    args = parser.parse_args(argv)
    if args.size % bench.UPSAMPLING:
        parser.error(f"--size must be a multiple of {bench.UPSAMPLING}, got {args.size}")
    return args


def main(argv=None) -> dict[str, list[dict]]:
    args = parse_args(argv)
    ceilings = json.loads(args.ceilings.read_text())["ceilings"] if args.ceilings else H100_CEILINGS
    dtype, rate_key = POLICY_DTYPES[args.policy]
    report, peaks = {}, {}
    for decoder in args.decoders:
        recorder = run_recorded(decoder, args.size, args.batch, dtype, bench.SCALES[args.scale], args.block_tail,
                                args.fused_block)
        ops = recorder.ops
        rows = report[decoder] = summarise(ops, ceilings, rate_key)
        peaks[decoder] = recorder.peak_bytes
        total = sum(r["floor_ms"] for r in rows)
        print(f"\n{decoder}, {args.size} px, batch {args.batch}, {args.policy}: {len(ops)} kernel-launching ops, "
              f"eager floor {total:.3f} ms, peak of the forward's own tensors {recorder.peak_bytes / 2**30:.3f} GiB")
        print(f"{'kind':15s} {'ops':>5s} {'GB':>8s} {'GFLOP':>9s} {'floor ms':>9s} {'share':>6s}")
        for r in rows:
            print(f"{r['kind']:15s} {r['ops']:5d} {r['gb']:8.3f} {r['gflop']:9.1f} {r['floor_ms']:9.3f} {r['share']:6.1%}")
        if args.by_part:
            parts = report[f"{decoder} by part"] = by_part(ops, recorder.parts, ceilings, rate_key)
            print(f"{'part':38s} {'ops':>5s} {'GB':>8s} {'GFLOP':>9s} {'floor ms':>9s}")
            for r in parts:
                print(f"{r['part']:38s} {r['ops']:5d} {r['gb']:8.3f} {r['gflop']:9.1f} {r['floor_ms']:9.3f}")
    if len(peaks) == 2:
        nad, conv = (peaks[d] for d in bench.DECODERS)
        print(f"\npeak of the forward's own tensors, NAD / ConvStack-L: {nad / conv:.2f} "
              "(what bench_decoder's peak memory measures, less the allocator's rounding)")
    if args.fused_block:
        report["fused block per stage"] = fused_block_stages(args.size, args.batch, dtype, ceilings, rate_key)
    if args.training:
        for decoder in args.decoders:
            for checkpointing in (False, True):
                saved = saved_for_backward(decoder, args.size, args.batch, dtype, bench.SCALES[args.scale],
                                           args.block_tail, checkpointing, args.fused_block)
                how = " with grad checkpointing" if checkpointing else ""
                report[f"{decoder} saved for backward{how}"] = [{"module": k, "gib": v / 2**30} for k, v in saved.items()]
                print(f"\n{decoder}: saved for the backward{how} {sum(saved.values()) / 2**30:.3f} GiB")
                for module, nbytes in saved.items():
                    print(f"  {module:28s} {nbytes / 2**30:8.3f} GiB")
    return report


if __name__ == "__main__":
    main()
