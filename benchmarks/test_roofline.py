"""The per-operation roofline of benchmarks/roofline.py, checked against counts made independently."""

from __future__ import annotations

import torch

from benchmarks import bench_decoder as bench
from benchmarks import roofline


def test_flops_match_the_meta_flop_count_and_the_attention_formula():
    """matmul + convolution + attention FLOPs equal bench_decoder's count (FlopCounterMode + the
    attention hooks) for both decoders at the tiny scale."""
    scale = bench.SCALES["tiny"]
    for decoder in bench.DECODERS:
        ops = roofline.record(decoder, 64, 2, torch.float32, scale)
        case = bench.Case("decoder", "none", decoder, "torch" if decoder == "nad" else bench.NO_BACKEND, "fp32", 64, 2)
        work = bench.count_work(case, "tiny")
        assert sum(flops for _, _, flops in ops) == work["matmul"] + work["conv"] + work["attention"]


def test_bytes_and_floor_of_one_linear():
    """A lone Linear: bytes are input + weight + bias + output once; the floor is the larger of the
    bandwidth and compute times."""
    layer = torch.nn.Linear(32, 48).to("meta")
    recorder = roofline.OpRecorder()
    with torch.inference_mode(), recorder:
        layer(torch.empty(10, 32, device="meta"))
    (name, moved, flops), = recorder.ops
    assert roofline.kind_of(name) == "matmul"
    assert moved == 4 * (10 * 32 + 48 * 32 + 48 + 10 * 48) and flops == 2 * 10 * 32 * 48
    ceilings = {"copy_gbs": 1.0, "float32_tflops": 1e-3}  # 1 GB/s and 1 GFLOP/s: easy arithmetic
    (row,) = roofline.summarise(recorder.ops, ceilings, "float32_tflops")
    assert row["floor_ms"] == max(moved / 1e9, flops / 1e9) * 1e3 and row["share"] == 1.0


def test_cli_reports_both_decoders(capsys):
    report = roofline.main(["--scale", "tiny", "--size", "64", "--policy", "fp32-strict"])
    assert set(report) == set(bench.DECODERS)
    assert "eager floor" in capsys.readouterr().out


def test_fused_block_tail_keeps_the_flops_and_moves_fewer_bytes():
    """The fused proj + MLP op is charged the FLOPs of the three Linears it replaces (so the total is
    the meta FLOP count again) and, per block, 3 C elements per token (attn, x, out) plus its weights."""
    scale = bench.SCALES["tiny"]
    batch, size = 2, 64
    chain = roofline.record("nad", size, batch, torch.float32, scale)
    fused = roofline.record("nad", size, batch, torch.float32, scale, block_tail=True)
    assert sum(f for _, _, f in fused) == sum(f for _, _, f in chain)
    side = size // bench.UPSAMPLING
    expected = []
    for width in scale.widths:
        hidden = 4 * width
        weights = width * width + width + 2 * hidden * width + hidden + width
        expected += [4 * (3 * batch * side * side * width + weights)] * scale.depth
        side *= 2
    assert [moved for name, moved, _ in fused if name == "proj_residual_mlp_forward"] == expected
    assert sum(m for _, m, _ in fused) < sum(m for _, m, _ in chain)


def test_peak_counts_storages_while_any_view_of_them_lives():
    recorder = roofline.OpRecorder()
    with torch.inference_mode(), recorder:
        a = torch.empty(1000, device="meta")  # 4000 bytes
        b = a * 2
        del a
        c = (b + 1).view(10, 100)  # the view shares its storage: no new bytes
        del b
        d = torch.empty(500, device="meta")
        assert recorder.live_bytes == 4000 + 2000
        del c, d
    assert recorder.peak_bytes == 8000 and recorder.live_bytes == 0


def test_fused_block_tail_lowers_the_nad_peak():
    """Without the 4C hidden the NAD's forward holds fewer bytes at its peak (tiny scale)."""
    scale = bench.SCALES["tiny"]
    chain = roofline.run_recorded("nad", 64, 2, torch.float32, scale)
    fused = roofline.run_recorded("nad", 64, 2, torch.float32, scale, block_tail=True)
    assert 0 < fused.peak_bytes < chain.peak_bytes


def relu_output_bytes(decoder: str, scale) -> int:
    """The bytes of every ReLU output of one forward, read by forward hooks (independent of autograd)."""
    with torch.device("meta"):
        model = bench.Head(bench.build_decoder(decoder, scale)).train()
        bench.set_attention(model, bench.Attention(fused=True, backend=None, tail=False))
        features = bench.decoder_inputs(2, 64 // bench.UPSAMPLING, scale, torch.device("meta"))
    total = []
    for module in model.modules():
        if isinstance(module, torch.nn.ReLU):
            module.register_forward_hook(lambda m, a, out: total.append(out.numel() * out.element_size()))
    model(features)
    return sum(total)


def test_saved_for_backward_counts_each_relu_output_once():
    """A ReLU saves its output, and the Linear or convolution after it saves the same storage as its
    input: the breakdown gives those bytes to the ReLU, once."""
    scale = bench.SCALES["tiny"]
    for decoder in bench.DECODERS:
        saved = roofline.saved_for_backward(decoder, 64, 2, torch.float32, scale)
        assert saved["ReLU"] == relu_output_bytes(decoder, scale), decoder
        assert all(nbytes > 0 for nbytes in saved.values())


def test_fused_block_tail_saves_no_hidden():
    scale = bench.SCALES["tiny"]
    chain = roofline.saved_for_backward("nad", 64, 2, torch.float32, scale)
    fused = roofline.saved_for_backward("nad", 64, 2, torch.float32, scale, block_tail=True)
    assert "ReLU" not in fused and sum(fused.values()) < sum(chain.values())


def test_grad_checkpointing_keeps_only_the_block_inputs():
    """Checkpointed, a block keeps its inputs (one C-wide map a block) instead of what it saves
    inside (the ReLU outputs are gone); what the upsamplers save stays. NAD, whose blocks save most,
    keeps less than half."""
    scale = bench.SCALES["tiny"]
    totals = {}
    for decoder in bench.DECODERS:
        plain = roofline.saved_for_backward(decoder, 64, 2, torch.float32, scale)
        checkpointed = roofline.saved_for_backward(decoder, 64, 2, torch.float32, scale, grad_checkpointing=True)
        assert checkpointed[roofline.CHECKPOINTED_INPUTS] > 0 and "ReLU" not in checkpointed
        assert checkpointed["ConvTranspose2d"] == plain["ConvTranspose2d"]
        totals[decoder] = sum(checkpointed.values()), sum(plain.values())
    assert all(ckpt < plain for ckpt, plain in totals.values())
    assert totals["nad"][0] < totals["nad"][1] / 2


def test_fused_blocks_save_only_their_inputs():
    """A fused block (nad_block, recomputing backward) keeps its input map and nothing else: with every
    block fused the blocks' share is exactly their inputs' bytes, and the per-op blocks' attention and
    ReLU saves are gone; fusing up to a narrower width keeps the wide blocks' saves."""
    scale = bench.SCALES["tiny"]
    widest = max(scale.widths)
    model, features = roofline.meta_decoder("nad", 64, 2, torch.float32, scale, False, widest)
    inputs = []
    for block in model.decoder.blocks():
        block.register_forward_pre_hook(lambda module, args: inputs.append(args[0].numel() * args[0].element_size()))
    with torch.no_grad(), roofline.OpRecorder():  # the ops' custom-op path: fake kernels on meta tensors
        model(features)
    everything = roofline.saved_for_backward("nad", 64, 2, torch.float32, scale, fused_block=widest)
    assert everything["NADBlock"] == sum(inputs)
    assert "ReLU" not in everything and "NeighborhoodAttention2d" not in everything
    narrow = roofline.saved_for_backward("nad", 64, 2, torch.float32, scale, fused_block=min(scale.widths))
    plain = roofline.saved_for_backward("nad", 64, 2, torch.float32, scale)
    assert 0 < narrow["ReLU"] < plain["ReLU"]
    assert sum(everything.values()) < sum(narrow.values()) < sum(plain.values())


def test_parts_cover_every_op_and_every_stage():
    """Each op is charged to one part; the parts' floors add up to the whole forward's, and every stage
    has its blocks and its upsampling (the last its output projection) in both decoders, the fused
    NAD blocks included."""
    scale = bench.SCALES["paper"]
    for decoder, fused_block in (("nad", 0), ("nad", 128), ("convstack-l", 0)):
        recorder = roofline.run_recorded(decoder, 256, 1, torch.bfloat16, scale, fused_block=fused_block)
        assert len(recorder.parts) == len(recorder.ops)
        rows = roofline.by_part(recorder.ops, recorder.parts, roofline.H100_CEILINGS, "bfloat16_tflops")
        whole = roofline.summarise(recorder.ops, roofline.H100_CEILINGS, "bfloat16_tflops")
        assert abs(sum(r["floor_ms"] for r in rows) - sum(r["floor_ms"] for r in whole)) < 1e-9
        assert sum(r["ops"] for r in rows) == len(recorder.ops)
        names = {r["part"] for r in rows}
        for level in range(1, 6):
            assert f"stage {level} blocks" in names, (decoder, level)
            assert (f"stage {level} upsample" if level < 5 else "stage 5 output projection") in names
        # the fused blocks carry the attention and MLP FLOPs of their stage: far more than a projection
        blocks = {r["part"]: r["gflop"] for r in rows if r["part"].endswith("blocks")}
        assert min(blocks.values()) > 10 * max(r["gflop"] for r in rows if "input projection" in r["part"]
                                                and r["part"] != "stage 1 input projection")


def test_a_part_inside_a_part_returns_to_its_enclosing_label():
    recorder = roofline.OpRecorder()
    recorder.enter("stage 1 rest")
    recorder.enter("stage 1 blocks")
    recorder.leave("stage 1 blocks")
    assert recorder.part == "stage 1 rest"
    recorder.leave("stage 1 rest")
    assert recorder.part == roofline.OUTSIDE_PARTS
