"""The benchmark harness's own contracts (timing and environment records)."""

from __future__ import annotations

import pathlib
import re

import torch

from benchmarks import harness


def test_the_commit_is_git_heads_unless_the_copy_names_its_own(monkeypatch):
    harness._commit.cache_clear()
    monkeypatch.delenv("SURGE_SOURCE_COMMIT", raising=False)
    try:
        from_git = harness._commit()
        assert from_git is None or re.fullmatch(r"[0-9a-f]{7,}(\+dirty)?", from_git)
        harness._commit.cache_clear()
        monkeypatch.setenv("SURGE_SOURCE_COMMIT", "0123abc")
        assert harness.environment("cpu")["commit"] == "0123abc"
    finally:
        harness._commit.cache_clear()


def test_peak_memory_runs_the_call_off_a_gpu_too():
    """Callers rely on the call's effects (a capture, a compile); off a GPU the peak is NaN."""
    calls = []
    peak = harness.peak_memory_mib(lambda: calls.append(torch.ones(3)), "cpu")
    assert calls and peak != peak


def test_natten_compiles_flex_only_where_natten_allows_it_and_for_16_bits(monkeypatch):
    """The benchmarks pass NATTEN's torch_compile with the call: on for bf16/fp16 once natten's own
    opt-in is set, never for fp32."""
    natten = __import__("pytest").importorskip("natten")
    monkeypatch.setattr(natten, "is_flex_compile_allowed", lambda: False)
    assert not harness.natten_flex_compiles() and not harness.natten_torch_compile(torch.bfloat16)
    monkeypatch.setattr(natten, "is_flex_compile_allowed", lambda: True)
    assert harness.natten_flex_compiles()
    assert [harness.natten_torch_compile(d) for d in (torch.bfloat16, torch.float16, torch.float32)] == [True, True, False]


def test_device_kernels_leave_out_the_gpu_spans_of_ranges_and_host_events():
    """A training step's profile files ``Optimizer.step#AdamW.step`` as a device event spanning its
    kernels: summed with them it counted the optimizer's kernel time twice."""
    from types import SimpleNamespace as Event

    cuda, cpu = torch.autograd.DeviceType.CUDA, torch.autograd.DeviceType.CPU
    kernel = Event(key="multi_tensor_apply_kernel", device_type=cuda, is_user_annotation=False)
    span = Event(key="Optimizer.step#AdamW.step", device_type=cuda, is_user_annotation=True)
    older = Event(key="gemm", device_type=cuda)  # a torch without the attribute: a kernel
    host = Event(key="aten::mm", device_type=cpu, is_user_annotation=False)
    assert harness.device_kernels([kernel, span, older, host]) == [kernel, older]


def test_range_kernel_ms_sums_the_kernels_inside_a_range_and_not_its_span():
    """A part's range holds ops whose kernels are its busy time; the profiler also files the range's own
    span on the GPU timeline (idle gaps included) as a kernel named like the range: skipped."""
    from types import SimpleNamespace as Event

    def kernel(name, us):
        return Event(name=name, duration=us)

    def op(name, kernels=(), children=(), device="DeviceType.CPU"):
        return Event(name=name, kernels=list(kernels), cpu_children=list(children), device_type=device)

    gemm = op("aten::mm", [kernel("sm90_gemm", 30.0)])
    nested = op("aten::linear", [], [gemm, op("aten::add", [kernel("add_kernel", 5.0)])])
    part = op("stage 1 blocks", [kernel("stage 1 blocks", 900.0)], [nested, op("aten::view")])
    again = op("stage 1 blocks", [], [op("aten::relu", [kernel("relu_kernel", 2.0)])])
    gpu_side = op("stage 1 blocks", [], [], device="DeviceType.CUDA")  # the annotation's own event
    other = op("stage 2 blocks", [], [op("aten::mm", [kernel("sm90_gemm", 7.0)])])
    # a stage's own range holds its parts' ranges: their kernels are theirs, not the stage's
    stage = op("stage 2 rest", [], [other, op("aten::cat", [kernel("cat_kernel", 3.0)])])
    prof = Event(events=lambda: [part, gemm, nested, again, gpu_side, stage, other])
    labels = ["stage 1 blocks", "stage 2 blocks", "stage 3 blocks", "stage 2 rest"]
    times = harness.range_kernel_ms(prof, labels)  # no GPU-side span with a time range: the ops' kernels
    expected = {"stage 1 blocks": (30.0 + 5.0 + 2.0) / 1e3, "stage 2 blocks": 7.0 / 1e3, "stage 3 blocks": 0.0,
                "stage 2 rest": 3.0 / 1e3}
    assert times.keys() == expected.keys()
    assert all(abs(times[k] - v) < 1e-12 for k, v in expected.items()), times


def test_range_kernel_ms_counts_every_kernel_in_the_innermost_gpu_span_it_starts_in():
    """With the ranges' GPU-side spans on the timeline, a kernel the profiler ties to no op (a Triton
    launch) counts for the range it ran in; nested spans keep their own kernels; idle gaps count for none."""
    from types import SimpleNamespace as Event

    def on_gpu(name, start, end):
        return Event(name=name, device_type="DeviceType.CUDA", time_range=Event(start=start, end=end),
                     kernels=[], cpu_children=[])

    events = [
        on_gpu("stage 2 rest", 100.0, 400.0), on_gpu("stage 2 blocks", 150.0, 300.0),
        on_gpu("stage 2 blocks", 310.0, 380.0),
        on_gpu("cat_kernel", 100.0, 110.0),  # the stage's own
        on_gpu("sm90_gemm", 150.0, 170.0), on_gpu("nad_block_fwd", 200.0, 290.0),  # the first block's (Triton)
        on_gpu("add_kernel", 300.0, 305.0),  # between the blocks: the stage's
        on_gpu("nad_block_fwd", 310.0, 380.0),  # the second block's
        on_gpu("before_any_part", 10.0, 50.0),  # outside every span: counts for none
        Event(name="stage 2 blocks", device_type="DeviceType.CPU", kernels=[], cpu_children=[]),
    ]
    times = harness.range_kernel_ms(Event(events=lambda: events), ["stage 2 rest", "stage 2 blocks", "stage 3 blocks"])
    expected = {"stage 2 rest": 15.0 / 1e3, "stage 2 blocks": (20.0 + 90.0 + 70.0) / 1e3, "stage 3 blocks": 0.0}
    assert all(abs(times[k] - v) < 1e-12 for k, v in expected.items()), times


def test_committed_results_name_no_path_of_the_machine_that_ran_them():
    """A result names its output folder as given on the command line, relative to the repository
    (``--out gpu_out``), never the absolute path of the machine it ran on."""
    import re

    results = pathlib.Path(__file__).with_name("results")
    absolute = re.compile(r"(?<![\w.])/(?:work|root|home|tmp|Users|opt|mnt|scratch)/[\w.-]+")
    found = {}
    for path in results.rglob("*"):
        if path.suffix in (".md", ".json", ".txt", ".csv") and path.is_file():
            hits = absolute.findall(path.read_text(errors="replace"))
            if hits:
                found[str(path.relative_to(results))] = sorted(set(hits))[:3]
    assert not found, found
