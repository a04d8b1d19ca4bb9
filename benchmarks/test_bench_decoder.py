"""Small versions of the decoder benchmarks, on whatever device is present (pytest-benchmark).

    pytest benchmarks/ --benchmark-only        # tiny widths at 64 px on a CPU, paper widths at 256 px on a GPU

The full suite is ``python benchmarks/bench_decoder.py`` (see its --help); these reproduce its
pieces in one command and check that every piece returns sane output.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib

import pytest
import torch

from benchmarks import bench_decoder as bench
from tests.torch_flags import untraceable_autocast_probe

DEVICE = torch.device("cuda" if torch.cuda.is_available() else "cpu")
SCALE_NAME = "paper" if DEVICE.type == "cuda" else "tiny"
SCALE = bench.SCALES[SCALE_NAME]
SIZE = 256 if DEVICE.type == "cuda" else 64
# On a CPU the fused op's torch reference (Triton kernels would run in the interpreter: tooling, not speed).
BACKEND = bench.best_backend(bench.BACKENDS) if DEVICE.type == "cuda" else "torch"


def _case(mode: str, decoder: str, policy: str = "fp32", encoder: str = "none") -> bench.Case:
    backend = bench.NO_BACKEND if decoder == "convstack-l" else BACKEND
    return bench.Case(mode, encoder, decoder, backend, policy, SIZE, 1)


def _run(benchmark, case: bench.Case):
    policy = bench.POLICIES[case.policy]
    with policy.flags():
        workload = bench.make_workload(case, SCALE, DEVICE)
    inference = torch.inference_mode() if case.mode != "train" else torch.enable_grad()
    scope = policy.autocast_scope(DEVICE) if case.mode != "train" else torch.autocast(DEVICE.type, enabled=False)
    with policy.flags(), inference, scope:
        def call():
            out = workload.once()
            bench.harness.synchronize(DEVICE)
            return out

        return benchmark.pedantic(call, rounds=3, warmup_rounds=1, iterations=1)


@pytest.mark.parametrize("decoder", bench.DECODERS)
@pytest.mark.parametrize("policy", ["fp32", "bf16"])
def test_decoder_forward(benchmark, decoder, policy):
    out = _run(benchmark, _case("decoder", decoder, policy))
    assert out.shape == (1, SIZE, SIZE, 3)
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("decoder", bench.DECODERS)
@pytest.mark.parametrize("policy", ["fp32", "bf16"])
def test_full_model_forward(benchmark, decoder, policy):
    points = _run(benchmark, _case("model", decoder, policy, encoder="dinov2-l"))
    assert points.shape == (1, SIZE, SIZE, 3) and points.dtype == torch.float32
    assert torch.isfinite(points).all() and (points[..., 2] > 0).all()  # z = e^rho


@pytest.mark.parametrize("decoder", bench.DECODERS)
def test_training_step(benchmark, decoder):
    loss = _run(benchmark, _case("train", decoder))
    assert loss.dim() == 0 and math.isfinite(float(loss))


def test_flops_match_design(benchmark):
    """DESIGN section 6 at 512 px: NAD 481 GFLOP linear + conv, 32 GFLOP attention; ConvStack-L 675."""
    def count():
        return {d: bench.count_work.__wrapped__(bench.Case("decoder", "none", d, "torch" if d == "nad" else "-",
                                                           "fp32", 512, 1), "paper") for d in bench.DECODERS}

    work = benchmark.pedantic(count, rounds=1, iterations=1)
    nad, conv = work["nad"], work["convstack-l"]
    # 4 N k^2 D heads per block, 3 blocks per stage, stage l: (32 * 2^l)^2 tokens, 16 / 2^l heads of 64.
    attention = sum(3 * 4 * (32 * 2**level) ** 2 * 81 * 64 * (16 // 2**level) for level in range(5))
    assert nad["attention"] == attention
    assert nad["matmul"] + nad["conv"] == pytest.approx(481e9, rel=0.01)
    assert conv["total"] == pytest.approx(675e9, rel=0.01)


@pytest.mark.slow
def test_script_end_to_end(benchmark, tmp_path):
    """The command line on tiny sizes: JSON, markdown and plots, unavailable backends skipped with a reason."""
    argv = ["--device", DEVICE.type, "--quick", "--sizes", str(SIZE), "--policies", "fp32", "bf16",
            "--backends", "cuda", BACKEND, "--compile", "none", "--iters", "3", "--warmup", "1",
            "--scenes", "1", "--profile", "--out", str(tmp_path), "--scale", SCALE_NAME]
    path = benchmark.pedantic(bench.main, args=(argv,), rounds=1, iterations=1)
    result = json.loads(path.read_text())
    rows = result["rows"]
    assert result["env"]["command"] and result["env"]["card"]
    assert result["adamw"] == "fused" and result["param_grads"] == "gemm"
    assert {r["mode"] for r in rows} == {"decoder", "model", "train"}
    timed = [r for r in rows if "ms" in r]
    assert timed and all(r["ms"] > 0 and r["iters"] == 3 for r in timed)
    assert all("vs_convstack" in r for r in timed if r["decoder"] == "nad")
    assert all(r.get("gflop", 0) > 0 for r in timed), [r.get("flops_note") for r in timed]
    if bench.Attention.parse("cuda").unavailable():
        assert all(r.get("skipped") for r in rows if r["backend"] == "cuda")
    assert {q["policy"] for q in result["quality"]} == {"fp32", "bf16"}
    assert all(q["points_rel_l2"] < 0.1 for q in result["quality"])
    assert result["profiles"] and all(p["kernels"] for p in result["profiles"])
    # with the training rows, each decoder's training step is profiled too
    assert {(p["decoder"], p["mode"]) for p in result["profiles"]} >= {("nad", "train"), ("convstack-l", "train")}
    md = path.with_suffix(".md")
    assert md.exists() and "## All rows" in md.read_text()
    latency = path.with_name(path.stem + "_latency.png")
    assert latency.exists()
    latency.unlink()
    bench.main(["--plots-only", str(path)])
    assert latency.exists()


@pytest.mark.parametrize("form", bench.ADAMW_FORMS)
def test_adamw_takes_its_form_on_a_gpu_only(monkeypatch, form):
    """--adamw: fused or foreach on a GPU (capturable for a captured step); foreach on a CPU whatever
    the form, the per-tensor loop on the meta device (where neither multi-tensor form runs)."""
    monkeypatch.setitem(bench._adamw, "form", form)
    parameters = [torch.nn.Parameter(torch.zeros(3))]
    cpu = bench.adamw(parameters, torch.device("cpu"), capturable=True).defaults
    assert cpu["foreach"] and not cpu["fused"] and not cpu["capturable"]
    meta = bench.adamw([torch.nn.Parameter(torch.zeros(3, device="meta"))], torch.device("meta")).defaults
    assert not meta["foreach"] and not meta["fused"]
    if DEVICE.type == "cuda":
        gpu = bench.adamw([torch.nn.Parameter(torch.zeros(3, device="cuda"))], DEVICE, capturable=True).defaults
        assert gpu["capturable"] and bool(gpu["fused"]) == (form == "fused") and bool(gpu["foreach"]) == (form == "foreach")


def test_tail_suffix_fuses_every_block_tail():
    """'<backend>+tail' keeps that attention and ends each NAD block in proj_residual_mlp; same output."""
    from surge.models.nad import NADBlock

    assert bench.Attention.parse("cuda+tail") == bench.Attention(fused=True, backend="cuda", tail=True)
    assert bench.Attention.parse("natten+tail") == bench.Attention(fused=False, backend="natten", tail=True)
    torch.manual_seed(0)
    model = bench.Head(bench.build_decoder("nad", bench.SCALES["tiny"])).eval()
    features = bench.decoder_inputs(1, 4, bench.SCALES["tiny"], torch.device("cpu"))
    outputs = {}
    for name in ("torch", "torch+tail"):
        bench.set_attention(model, bench.Attention.parse(name))
        blocks = [m for m in model.modules() if isinstance(m, NADBlock)]
        assert blocks and all(b.fused_tail == name.endswith("+tail") for b in blocks)
        with torch.no_grad():
            outputs[name] = model(features)
    torch.testing.assert_close(outputs["torch+tail"], outputs["torch"], rtol=1e-5, atol=1e-5)


def test_resident_bytes_are_the_rows_own():
    """A row's peak memory starts from its own model, inputs and optimizer state, not from everything
    allocated (the script keeps other models cached). Training adds AdamW's two moments per parameter
    once the first step has made them."""
    case = _case("train", "nad", policy="fp32-strict")
    workload = bench.make_workload(case, SCALE, DEVICE)
    params = bench.parameter_bytes(workload.module)
    before = workload.resident_bytes()
    assert before > params
    other_model = bench.make_workload(_case("decoder", "convstack-l"), SCALE, DEVICE)  # noqa: F841 -- resident
    assert workload.resident_bytes() == before
    workload.once()
    assert workload.resident_bytes() - before >= 2 * params


@pytest.mark.slow
@pytest.mark.parametrize("attention", ["torch", "torch+tail"])
def test_whole_nad_compiles_without_graph_breaks(attention, monkeypatch):
    """The compiled rows' protocol, torch.compile(dynamic=True), traces the whole NAD (fused attention
    core, and with '+tail' the fused block tails) as one graph, and matches eager (aot_eager here: the
    graph capture is what is under test, not inductor's CPU code)."""
    untraceable_autocast_probe(monkeypatch)  # what torch 2.11 cannot trace stays out of the graph
    torch.manual_seed(0)
    model = bench.Head(bench.build_decoder("nad", bench.SCALES["tiny"])).eval()
    bench.set_attention(model, bench.Attention.parse(attention))
    features = bench.decoder_inputs(1, 4, bench.SCALES["tiny"], torch.device("cpu"))
    with torch.no_grad():
        want = model(features)
        got = torch.compile(model, fullgraph=True, dynamic=True, backend="aot_eager")(features)
    for g, w in zip(got, want):
        if w is not None:
            torch.testing.assert_close(g, w, rtol=1e-6, atol=1e-6)


def test_graph_breaks_lists_what_tracing_makes_of_each_backend(tmp_path, monkeypatch):
    """--graph-breaks traces each NAD backend and policy and writes graphs, breaks and reasons (none
    here: the whole NAD is one graph on these backends); a forced break is reported with its reason."""
    untraceable_autocast_probe(monkeypatch)
    argv = ["--device", "cpu", "--scale", "tiny", "--sizes", "64", "--policies", "fp32", "--backends", "torch",
            "torch+tail", "--graph-breaks", "--out", str(tmp_path)]
    rows = json.loads(bench.main(argv).read_text())["rows"]
    assert [(r["backend"], r["graphs"], r["breaks"]) for r in rows] == [("torch", 1, 0), ("torch+tail", 1, 0)]
    import surge_ops

    real = surge_ops.na2d_qknorm_rope

    def breaking(*args, **kwargs):
        torch._dynamo.graph_break()
        return real(*args, **kwargs)

    from surge.models import nad

    monkeypatch.setattr(nad.surge_ops, "na2d_qknorm_rope", breaking)
    rows = json.loads(bench.main(argv[:-4] + ["--backends", "torch", "--graph-breaks", "--out", str(tmp_path)])
                      .read_text())["rows"]
    assert rows[0]["breaks"] > 0 and "graph_break" in rows[0]["reasons"], rows


def test_decoders_picks_the_rows_that_run():
    args = bench.parse_args(["--device", "cpu", "--decoders", "convstack-l", "--backends", "torch", "--no-train",
                             "--sizes", "64", "--batches", "1", "--policies", "fp32", "bf16", "--encoders", "none"])
    assert {case.decoder for case in bench.cases(args)} == {"convstack-l"} and len(bench.cases(args)) == 2
    both = bench.parse_args(["--device", "cpu", "--backends", "torch", "--no-train", "--sizes", "64", "--batches", "1",
                             "--policies", "fp32", "--encoders", "none"])
    assert {case.decoder for case in bench.cases(both)} == {"nad", "convstack-l"}
    with pytest.raises(SystemExit):
        bench.parse_args(["--device", "cpu", "--decoders", "unet"])


def test_backend_names_are_the_registered_ones():
    """Every backend a row names is one the op registers (no process-wide variant switches: a variant
    is a backend of its own, such as 'triton-tma')."""
    assert bench.Attention.parse("triton-tma+tail") == bench.Attention(fused=True, backend="triton-tma", tail=True)
    assert bench.Attention.parse("unfused-triton-tma") == bench.Attention(fused=False, backend="triton-tma")
    with pytest.raises(SystemExit):
        bench.parse_args(["--device", "cpu", "--backends", "cuda-staged"])


def test_report_lists_the_host_operations_of_a_profile(tmp_path):
    """A GPU profile carries the top host operations beside the kernels; the markdown shows both."""
    import shutil

    source = next(pathlib.Path(__file__).parent.glob("results/decoder_tail_*.json"))
    path = tmp_path / source.name
    shutil.copy(source, path)
    result = json.loads(path.read_text())
    profile = result["profiles"][0]
    profile["host_ops"] = [{"kernel": "aten::linear", "calls": 75, "ms_per_call": 0.9, "share": 0.2}]
    path.write_text(json.dumps(result))
    bench.main(["--plots-only", str(path)])
    md = path.with_suffix(".md").read_text()
    assert "## Top host operations (self CPU time): NAD (cuda) forward, bf16, 512 px, eager" in md
    assert "aten::linear" in md and md.count("## Top kernels") == len(result["profiles"])


@pytest.mark.parametrize("dispatch", ["eager", "device-time"])
def test_eager_dispatch_sets_the_ranking_of_every_row(tmp_path, monkeypatch, dispatch):
    """--eager-dispatch device-time runs the whole matrix inside surge_ops.device_time_only(), and the
    result says so; the default leaves the ranking as a user's eager call has it."""
    from surge_ops import _dispatch

    seen = []

    def run_matrix(args, settings, ceilings_measured=None):
        seen.append(_dispatch._device_time_only)
        return [], [], []

    monkeypatch.setattr(bench, "run_matrix", run_matrix)
    path = bench.main(["--device", "cpu", "--quick", "--sizes", str(SIZE), "--compile", "none", "--scenes", "0",
                       "--out", str(tmp_path), "--scale", SCALE_NAME, "--eager-dispatch", dispatch])
    result = json.loads(path.read_text())
    assert seen == [dispatch == "device-time"] and not _dispatch._device_time_only
    assert result["eager_dispatch"] == dispatch
    assert ("--eager-dispatch device-time" in result["notes"]) == (dispatch == "device-time")


def test_merge_keeps_each_comparison_inside_its_run(tmp_path):
    """Two runs of one card merge into one result whose headline pairs each NAD row with the
    ConvStack-L row of its own run and compile state; runs from different cards are refused."""
    results = pathlib.Path(__file__).parent / "results"
    sources = [results / "decoder_sweep_nvidia-h100-80gb-hbm3_2026-12-14.json",  # eager
               results / "decoder_policies_nvidia-h100-80gb-hbm3_2026-12-14.json"]  # compiled at 512 px
    runs = [json.loads(source.read_text()) for source in sources]
    path = bench.main(["--merge", *map(str, sources), "--out", str(tmp_path)])
    merged = json.loads(path.read_text())
    assert len(merged["rows"]) == sum(len(run["rows"]) for run in runs)
    assert [row["run"] for row in merged["rows"]] == [i for i, run in enumerate(runs) for _ in run["rows"]]
    assert [env["file"] for env in merged["env"]["merged"]] == [source.name for source in sources]

    def ms(run, decoder, policy):
        (row,) = [r for r in runs[run]["rows"] if r["mode"] == "decoder" and r["decoder"] == decoder
                  and r["policy"] == policy and r["size"] == 512 and r["batch"] == 1 and r.get("backend") in
                  ("cuda", bench.NO_BACKEND) and "ms" in r]
        return row["ms"]

    headline = {(h["comparison"], h["ran"]): h for h in bench.headline_rows(merged["rows"]) if h["backend"] == "cuda"}
    for run, how in ((0, "eager"), (1, "compiled")):
        h = headline[("NAD (bf16) / ConvStack-L (bf16)", how)]
        assert h["ratio"] == ms(run, "nad", "bf16") / ms(run, "convstack-l", "bf16")
    md = path.with_suffix(".md").read_text()
    assert "--merge decoder_sweep_" in md and "## Runs merged here" in md
    assert path.with_name(path.stem + "_ratio.png").exists()

    other = tmp_path / "other_card.json"
    other.write_text(json.dumps(dict(runs[1], env=dict(runs[1]["env"], card="NVIDIA H200"))))
    with pytest.raises(SystemExit, match="different cards"):
        bench.main(["--merge", str(sources[0]), str(other), "--out", str(tmp_path)])


def test_quality_with_trained_weights_loads_the_saved_model(tmp_path):
    """--weights runs the saved model itself: on a CPU, where TF32 does not exist, fp32 and tf32 equal
    fp32-strict exactly, while bf16 autocast on the decoder moves the points; a folder without a
    config is refused by name."""
    from surge.models.surge import SurGe

    torch.manual_seed(0)
    SurGe.from_config(bench.model_config("dinov2-l", "nad", SCALE)).save_pretrained(tmp_path / "model")
    args = bench.parse_args(["--device", "cpu", "--scale", "tiny", "--sizes", "64", "--scenes", "1",
                             "--policies", "fp32-strict", "fp32", "bf16", "--backends", "torch",
                             "--weights", str(tmp_path / "model")])
    settings = bench.Settings(torch.device("cpu"), "tiny", 0, 1, 1, 1.0)
    rows, source = bench.quality_rows(args, settings)
    by_policy = {row["policy"]: row for row in rows}
    assert set(by_policy) == {"fp32", "bf16"} and "trained weights from model" in source
    assert by_policy["fp32"]["points_rel_l2"] == 0.0
    assert 0.0 < by_policy["bf16"]["points_rel_l2"] < 0.1
    assert all(row["decoder"] == "nad" and row["backend"] == "torch" for row in rows)
    with pytest.raises(SystemExit):
        bench.parse_args(["--weights", str(tmp_path)])


@pytest.mark.slow
def test_grad_checkpointing_rows_sit_beside_the_plain_training_rows(tmp_path):
    """--grad-checkpointing adds training rows of both decoders with recomputed blocks; their ratio is
    taken against the checkpointed ConvStack-L, and two steps give the same loss either way."""
    argv = ["--device", "cpu", "--scale", "tiny", "--sizes", "64", "--batches", "1", "--policies", "fp32",
            "--backends", "torch", "--encoders", "none", "--compile", "none", "--iters", "2", "--warmup", "1",
            "--scenes", "0", "--grad-checkpointing", "--out", str(tmp_path)]
    rows = json.loads(bench.main(argv).read_text())["rows"]
    train = [r for r in rows if r["mode"] == "train"]
    assert sorted((r["decoder"], bool(r.get("grad_checkpointing"))) for r in train) == [
        ("convstack-l", False), ("convstack-l", True), ("nad", False), ("nad", True)]
    assert all("ms" in r and "vs_convstack" in r for r in train if r["decoder"] == "nad")
    by = {(r["decoder"], bool(r.get("grad_checkpointing"))): r for r in train}
    assert by[("nad", True)]["vs_convstack"] == by[("nad", True)]["ms"] / by[("convstack-l", True)]["ms"]

    case = bench.Case("train", "none", "nad", "torch", "fp32", 64, 1)
    losses = []
    for checkpointed in (False, True):
        torch.manual_seed(0)
        workload = bench.make_workload(dataclasses.replace(case, grad_checkpointing=checkpointed),
                                       bench.SCALES["tiny"], torch.device("cpu"))
        workload.once()  # the first step's gradients (through the recomputed blocks) move the weights
        losses.append(float(workload.once()))
    assert losses[0] == losses[1]


def test_graphed_module_replays_each_signature_on_fresh_inputs():
    """The cuda-graphs rows' wrapper: each call sees its own inputs (copied into the capture's static
    buffers), a new shape or non-tensor argument is a new capture, and a failed capture raises instead of
    running eagerly under a 'graphs' label."""
    module = torch.nn.Linear(5, 3)
    graphed = bench.GraphedModule(lambda x, scale: module(x) * scale, torch.device("cpu"))
    with torch.no_grad():
        for shape, scale in [((4, 5), 2), ((4, 5), 2), ((7, 5), 2), ((4, 5), 3)]:
            x = torch.randn(shape)
            torch.testing.assert_close(graphed(x, scale), module(x) * scale, rtol=0, atol=0)
    assert graphed.cache.captures == 3 and graphed.cache.replays == 4
    # the rows of every policy share one model: autocast (and the TF32 switches) are part of the signature
    x = torch.randn(4, 5)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, cache_enabled=False):
        got, want = graphed(x, 2), module(x) * 2
    assert got.dtype == torch.bfloat16 and graphed.cache.captures == 4
    torch.testing.assert_close(got, want, rtol=0, atol=0)

    def refuses_capture(fn, inputs, pool):
        raise RuntimeError("operation not permitted when stream is capturing")

    failing = bench.GraphedModule(module, torch.device("cpu"))
    failing.cache.capture = refuses_capture
    with pytest.raises(RuntimeError, match="CUDA graph capture failed: RuntimeError: operation not permitted"):
        failing(torch.randn(2, 5))

    from surge_ops import _dispatch

    def refuses_the_device_time_choice(fn, inputs, pool):
        if _dispatch._device_time_only:
            raise RuntimeError("no TMA here")
        return bench.capture_eagerly(fn, inputs, pool)

    relabelled = bench.GraphedModule(module, torch.device("cpu"))
    relabelled.cache.capture = refuses_the_device_time_choice
    with pytest.raises(RuntimeError, match="chosen by device time failed: RuntimeError: no TMA here"):
        relabelled(torch.randn(2, 5))


@pytest.mark.parametrize("dispatch", ["device-time", "eager"])
def test_graphed_module_captures_and_checks_under_its_dispatch(dispatch):
    """--graphs-dispatch: the captures choose backends inside surge_ops.device_time_only() (as SurGe.infer)
    or as an eager call would; the eager reference a replay is checked against runs under the same choice."""
    from surge_ops import _dispatch

    seen = []

    class Recording(torch.nn.Linear):
        def forward(self, x):
            seen.append(_dispatch._device_time_only)
            return x * 2

    module = Recording(1, 1)
    compiler = bench.Compiler("all", 1e9, bench.CUDA_GRAPHS, dispatch)
    graphed = compiler.wrap(module)
    graphed.cache.capture = lambda fn, inputs, pool: (fn(*inputs), bench.capture_eagerly(fn, inputs, pool))[1]
    graphed(torch.ones(3))
    with graphed.same_dispatch():
        module(torch.ones(3))
    assert seen == [dispatch == "device-time", False, dispatch == "device-time"]
    assert _dispatch._device_time_only is False


@pytest.mark.slow
def test_cuda_graphs_mode_labels_its_rows_and_matches_eager(tmp_path):
    """--compile all --compile-mode cuda-graphs: every inference row runs through GraphedModule (no
    torch.compile), every training row as one CapturedStep (forward, loss, backward, AdamW), each
    recorded as such and checked against its eager twin first."""
    argv = ["--device", "cpu", "--scale", "tiny", "--sizes", "64", "--batches", "1", "--policies", "fp32", "bf16",
            "--backends", "torch", "--encoders", "none", "dinov2-l", "--compile", "all", "--compile-mode",
            bench.CUDA_GRAPHS, "--iters", "2", "--warmup", "1", "--scenes", "0", "--profile", "--out", str(tmp_path)]
    path = bench.main(argv)
    result = json.loads(path.read_text())
    assert result["compile_mode"] == bench.CUDA_GRAPHS
    # the profiles run what the rows ran: the training step captured whole too
    assert {(p["decoder"], p["mode"], p["ran"]) for p in result["profiles"]} >= {
        (decoder, mode, "CUDA graphs") for decoder in bench.DECODERS for mode in ("decoder", "train")}
    rows = [r for r in result["rows"] if "ms" in r]
    assert rows and all(r["compiled"] for r in rows), [r.get("compile_note") for r in rows]
    assert all(bench.ran(r) == "CUDA graphs" for r in rows)
    assert all(r["replay_rel_l2"] <= bench.REPLAY_TOLERANCE for r in rows)
    train = [r for r in rows if r["mode"] == "train"]
    assert {r["decoder"] for r in train} == set(bench.DECODERS)
    assert all(r["replay_update_rel_l2"] <= bench.UPDATE_TOLERANCE for r in train)
    assert "CUDA graphs" in path.with_suffix(".md").read_text()


def test_a_replay_that_computes_something_else_is_refused():
    """A graph row first compares its replay with the eager call: another policy's capture (here: the
    output of a bf16 run where fp32 is due) or a stale input is an error, never a timed row."""
    x = torch.randn(64, 16)
    assert bench.replay_error(lambda: [x, None], lambda: [x.clone(), None]) == 0
    with pytest.raises(RuntimeError, match="differs from the eager call's by"):
        bench.replay_error(lambda: x, lambda: x.bfloat16().float())
    with pytest.raises(RuntimeError, match="differs"):
        bench.replay_error(lambda: (x, x), lambda: (x, torch.randn(64, 16)))


def test_a_captured_step_that_trains_something_else_is_refused():
    """A captured training row first runs one step eagerly and one replayed from the same state (the
    parameters and AdamW's moments put back in between): equal steps pass with their errors; a step
    whose second run differs (here: its learning rate changes between the two) is an error."""
    from surge.train.captured_step import CapturedStep

    torch.manual_seed(0)
    model = torch.nn.Linear(4, 2)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    x = torch.randn(8, 4)

    def step(x):
        loss = model(x).square().mean()
        loss.backward()
        optimizer.step()
        return loss.detach()

    captured = CapturedStep(step, [x], optimizer)
    captured(x)  # AdamW's state exists: the check must put it back too
    assert bench.step_replay_error(captured) == (0.0, 0.0)

    def drifting(x):
        optimizer.param_groups[0]["lr"] *= 3  # each run trains differently
        return step(x)

    with pytest.raises(RuntimeError, match="the captured step differs from the eager step"):
        bench.step_replay_error(CapturedStep(drifting, [x], optimizer))


def test_block_backend_names_the_widest_fused_block():
    """'block' keeps the model's default width, 'block-256' fuses blocks up to 256 channels; a bad width
    is a usage error naming the option."""
    assert bench.Attention.parse("block").block_max_width is None
    assert bench.Attention.parse("block-256") == bench.Attention(fused=True, backend=None, block=True,
                                                                 block_max_width=256)
    model = bench.Head(bench.build_decoder("nad", bench.SCALES["tiny"]))
    bench.set_attention(model, bench.Attention.parse("block-256"))
    assert {b.fused_block_max_width for b in model.decoder.blocks()} == {256}
    # the blocks left per op take the model's automatic attention backend, as SurGe runs them
    assert {b.execution.attention_backend for b in model.decoder.blocks()} == {None}
    bench.set_attention(model, bench.Attention.parse("block"))
    from surge.models.nad import FUSED_BLOCK_MAX_WIDTH

    assert {b.fused_block_max_width for b in model.decoder.blocks()} == {FUSED_BLOCK_MAX_WIDTH}
    for bad in ("block-", "block-0", "block-x"):
        with pytest.raises(SystemExit):
            bench.parse_args(["--backends", bad])


def test_by_part_rows_and_their_table(tmp_path):
    """--by-part: one row per decoder part and policy, each with its floor (device time is NaN on a
    CPU, host time measured), and the report's table with both decoders side by side and a total."""
    path = bench.main(["--device", "cpu", "--scale", "tiny", "--policies", "fp32-strict", "--backends", "torch",
                       "--sizes", "64", "--batches", "1", "--encoders", "none", "--no-train", "--scenes", "0",
                       "--iters", "1", "--warmup", "0", "--by-part", "--out", str(tmp_path)])
    result = json.loads(path.read_text())
    parts = result["parts"]
    assert {r["decoder"] for r in parts} == set(bench.DECODERS)
    for decoder in bench.DECODERS:
        mine = [r for r in parts if r["decoder"] == decoder]
        assert {f"stage {level} blocks" for level in range(1, 6)} <= {r["part"] for r in mine}
        assert all(r["floor_ms"] > 0 and r["host_ms"] > 0 for r in mine if r["part"].endswith("blocks"))
    table = bench.parts_table(parts)
    assert table[-1]["part"] == "total"
    nad_floor = sum(r["floor_ms"] for r in parts if r["decoder"] == "nad")
    assert abs(table[-1]["NAD floor ms"] - nad_floor) < 1e-12
    assert "Decoder parts against their floors" in path.with_suffix(".md").read_text()
