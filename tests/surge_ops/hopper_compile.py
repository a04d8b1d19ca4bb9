"""Compiles surge_ops' Triton kernels for Hopper (sm_90) without a GPU and prints, as JSON, each
compile's kernel, config, registers, local (spill) bytes and whether its PTX holds warpgroup MMAs and
bulk tensor copies. Run by test_triton_compiles_for_hopper.py in a process without TRITON_INTERPRET
(under the interpreter, @triton.jit gives functions Triton's compiler cannot take).

    python tests/surge_ops/hopper_compile.py tma block-tma general-1 general-2 general-3 unfused rows [--all-tiles]
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys


def nvidia_tools():
    import triton

    tools = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin")
    cuobjdump = os.path.join(tools, "cuobjdump")
    return cuobjdump if os.path.exists(cuobjdump) else None


def compile_for_hopper(fn, constexprs: dict, warps: int, stages: int, pointers=None, descriptors=None,
                       floats=("qk_scale", "scale")):
    """(ptx, registers, local bytes) of ``fn`` compiled for sm_90. Arguments not named are int32;
    ``pointers``: name -> element type; ``descriptors``: name -> (element type, block shape)."""
    import triton
    from triton.backends.compiler import GPUTarget

    pointers, descriptors = pointers or {}, descriptors or {}
    signature = {}
    for name in fn.arg_names:
        if name in constexprs:
            signature[name] = "constexpr"
        elif name in descriptors:
            dtype, block = descriptors[name]
            signature[name] = f"tensordesc<{dtype}[{','.join(map(str, block))}]>"
        elif name in pointers:
            signature[name] = f"*{pointers[name]}"
        elif name in floats or name in ("scale_log2", "eps"):
            signature[name] = "fp32"
        else:
            signature[name] = "i32"
    source = triton.compiler.ASTSource(fn=fn, signature=signature, constexprs=constexprs)
    kernel = triton.compile(source, target=GPUTarget("cuda", 90, 32), options={"num_warps": warps, "num_stages": stages})
    cubin = kernel.asm["cubin"]
    path = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"surge_ops_{fn.__name__}_{os.getpid()}.cubin")
    with open(path, "wb") as f:
        f.write(cubin)
    try:
        usage = subprocess.run([nvidia_tools(), "--dump-resource-usage", path], capture_output=True, text=True,
                               check=True).stdout
    finally:
        os.remove(path)
    registers = int(re.search(r"REG:(\d+)", usage).group(1))
    local = int(re.search(r"LOCAL:(\d+)", usage).group(1))
    return kernel.asm["ptx"], registers, local


def tma_cases(all_tiles: bool):
    from surge_ops.na2d import tma_kernels as tk

    def boxes(tile, boxes_of):
        tx, ty, band, *_ = tile
        hr, hc = tk.band_rows(band, ty, 9), tk.halo_width(ty, 9)
        tile_names, halo_names = boxes_of
        return {**{n: ("bf16", [1, tx, ty, 1, 64]) for n in tile_names},
                **{n: ("bf16", [1, hr, hc, 1, 64]) for n in halo_names}}

    forward = (("q_desc", "o_desc"), ("k_desc", "v_desc"))
    dq = (tk.DQ_BOXES["tile_boxes"], tk.DQ_BOXES["halo_boxes"])
    dkdv = (tk.DKDV_BOXES["tile_boxes"], tk.DKDV_BOXES["halo_boxes"])
    families = ((tk._na2d_fwd_tma_kernel, tk.TILES, forward, True), (tk._na2d_bwd_dq_tma_kernel, tk.DQ_TILES, dq, False),
                (tk._na2d_bwd_dkdv_tma_kernel, tk.DKDV_TILES, dkdv, False))
    for fn, tiles, boxes_of, persistent in families:
        for tile in (tiles if all_tiles else tiles[:1]):
            constexprs = dict(D=64, KX=9, KY=9, CX=False, CY=False, PRECISION="ieee", TX=tile[0], TY=tile[1], BAND=tile[2])
            if persistent:
                constexprs["PERSISTENT"] = tile[5]
            yield fn, constexprs, tile[3], tile[4], boxes(tile, boxes_of)


GENERAL_POINTERS = {name: "bf16" for name in ("Q", "K", "V", "EK", "EV", "O", "DO", "DQ", "DK", "DV")}
GENERAL_POINTERS.update(LSE="fp32", DELTA="fp32", DK_PART="fp32", DV_PART="fp32", TABLES="i32")


def general_cases(rank: int, all_tiles: bool):
    from surge_ops.na import triton_kernels as tk

    for tile in (tk.TILES[rank] if all_tiles else tk.TILES[rank][:1]):
        tx, ty, tz, block, warps, stages = tile
        for fn in (tk._na_fwd_kernel, tk._na_bwd_dq_kernel, tk._na_bwd_dkdv_kernel):
            constexprs = dict(D=64, KX=3, KY=3, KZ=3, CX=False, CY=False, CZ=True, PRECISION="ieee",
                              TX=tx, TY=ty, TZ=tz, BLOCK=block)
            yield fn, constexprs, warps, stages, GENERAL_POINTERS, None
    block_e, block_m, warps, stages = tk.EXTRA_TILE
    yield (tk._na_bwd_extra_kernel, dict(D=64, PRECISION="ieee", BLOCK_E=block_e, BLOCK_M=block_m), warps, stages,
           GENERAL_POINTERS, None)


def block_cases(all_tiles: bool):
    """nad_block's kernel with its TMA key/value loop, at the 512^2 x 64 stage's widths in bf16."""
    import triton.language as tl

    from surge_ops.na2d.tma_kernels import band_rows, halo_width
    from surge_ops.nad_block import triton_kernels as tk

    pointers = {name: "bf16" for name in ("X", "OUT", "KV", "QKV_W", "PROJ_W", "FC1_W", "FC2_W")}
    pointers.update({name: "fp32" for name in ("QKV_B", "QN_W", "QN_B", "KN_W", "KN_B", "PROJ_B", "FC1_B", "FC2_B",
                                                 "SIN", "COS")})
    configs = tk.gpu_configs(64, 256)
    for cfg in (configs if all_tiles else configs[:1]):
        kw = cfg.kwargs
        box = [1, band_rows(tk.TMA_BAND, kw["TY"], 9), halo_width(kw["TY"], 9), 1, 64]
        constexprs = dict(C=64, HEADS=1, HIDDEN=256, KX=9, KY=9, ROPE=True, COMPUTE=tl.bfloat16, OUT_DTYPE=tl.bfloat16,
                          DTYPES="torch.bfloat16", PRECISION="ieee", KV_TMA=True, **kw)
        yield (tk.nad_block_fwd.fn, constexprs, cfg.num_warps, cfg.num_stages, pointers, {"KV_DESC": ("bf16", box)})


def unfused_cases(all_tiles: bool):
    """NATTEN 0.17's unfused ops' kernels (surge_ops/na_unfused), 2-D, k = 7, with rpb, in fp32."""
    from surge_ops.na_unfused import triton_kernels as tk

    geometry = dict(KX=7, KY=7, KZ=1, CX=False, CY=False, CZ=False)
    fp32 = lambda *names: {name: "fp32" for name in names}  # noqa: E731
    for tile in (tk.DOT_TILES if all_tiles else tk.DOT_TILES[:1]):
        bm, bs, bd, warps = tile
        yield (tk._window_dot_kernel, dict(**geometry, HAS_BIAS=True, MASK_NEG_INF=True, BM=bm, BS=bs, BD=bd), warps,
               2, fp32("A", "R", "BIAS", "E", "OUT"), None)
    for tile in (tk.SUM_TILES if all_tiles else tk.SUM_TILES[:1]):
        bm, bs, bd, warps = tile
        yield tk._window_sum_kernel, dict(**geometry, BM=bm, BS=bs, BD=bd), warps, 2, fp32("W", "R", "E", "OUT"), None
        yield tk._inverse_sum_kernel, dict(**geometry, BM=bm, BS=bs, BD=bd), warps, 2, fp32("W", "A", "OUT"), None
    bn, bm, bd = tk.EXTRA_TILE
    yield tk._extra_sum_kernel, dict(BN=bn, BM=bm, BD=bd), 4, 2, fp32("W", "A", "OUT"), None
    bm, br = tk.BIAS_TILE
    yield tk._bias_grad_kernel, dict(KX=7, KY=7, KZ=1, BM=bm, BR=br), 4, 2, fp32("W", "PART"), None


def row_cases(all_tiles: bool):
    """na2d_qknorm_rope's LayerNorm + RoPE row kernels, bf16 q and k, q's and k's parameters of two
    dtypes (the kernels load each as its own)."""
    from surge_ops.na2d import triton_kernels as tk

    params = {"QW": "fp32", "QB": "fp32", "KW": "bf16", "KB": "bf16", "SIN": "fp32", "COS": "fp32"}
    rows = dict(D=64, ROPE=True, BLOCK_R=32)
    yield tk._norm_rope_rows_kernel, rows, 4, 3, {"SRC": "bf16", "DST": "bf16", **params}, None
    yield (tk._norm_rope_rows_bwd_kernel, rows, 4, 3, {"SRC": "bf16", "GRAD": "bf16", "DSRC": "bf16",
           "PARTIALS": "fp32", **params}, None)
    yield (tk._sum_partials_kernel, dict(D=64, BLOCK_P=64), 4, 3, {"PARTIALS": "fp32", "DQW": "fp32", "DQB": "fp32",
           "DKW": "bf16", "DKB": "bf16"}, None)


def main(argv: list[str]) -> list[dict]:
    all_tiles = "--all-tiles" in argv
    results = []
    for family in (a for a in argv if not a.startswith("--")):
        if family == "tma":
            cases = ((fn, c, w, s, {"LSE": "fp32", "DELTA": "fp32"}, d) for fn, c, w, s, d in tma_cases(all_tiles))
        elif family == "block-tma":
            cases = block_cases(all_tiles)
        elif family == "unfused":
            cases = unfused_cases(all_tiles)
        elif family == "rows":
            cases = row_cases(all_tiles)
        else:
            cases = general_cases(int(family.removeprefix("general-")), all_tiles)
        for fn, constexprs, warps, stages, pointers, descriptors in cases:
            ptx, registers, local = compile_for_hopper(fn, constexprs, warps, stages, pointers=pointers,
                                                       descriptors=descriptors)
            results.append({"family": family, "kernel": fn.__name__, "config": {**constexprs, "warps": warps,
                            "stages": stages}, "registers": registers, "local": local,
                            "wgmma": "wgmma.mma_async" in ptx, "bulk_copy": "cp.async.bulk.tensor" in ptx})
    return results


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
    print(json.dumps(main(sys.argv[1:]), default=str))
