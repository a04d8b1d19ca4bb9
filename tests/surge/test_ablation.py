"""``surge ablate`` on the CPU: the smoke ablation end to end, determinism, one changed weight changing one
row, resuming an interrupted run to the uninterrupted numbers, MoGe-format folders, torchrun."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from surge.ablation import runs as runs_module
from surge.ablation.report import METRICS
from surge.ablation.runs import DataSpec, RunClock, choose_initialisation, execute_run, load_result, plan_runs
from surge.ablation.scales import FULL, SMOKE
from surge.ablation.variants import ABLATIONS, VARIANTS, Variant, model_config
from surge.losses import global_point_loss
from surge.models.surge import SurGe
from surge.train.commands import main
from tests.surge.threads import one_thread  # noqa: F401  (autouse)

ROOT = Path(__file__).resolve().parents[2]
TIMING_KEYS = ("steps_per_s",)


def ablate(*arguments) -> int:
    return main(["ablate", "--smoke", "--threads", "1", *map(str, arguments)])


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """The smoke ablation, both ablations, run once for the module."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("ablate")
    try:
        assert ablate("--out", out) == 0
    finally:
        torch.set_num_threads(threads)
    return out


def planned(out: Path, scale=SMOKE, **data) -> list:
    variants = list(dict.fromkeys(row.variant for a in ABLATIONS.values() for row in a.rows))
    return plan_runs(variants, scale, DataSpec(**data), out)


def test_smoke_ablation_end_to_end(smoke):
    """Every variant of both ablations trains, evaluates and lands in the report (this is the test
    that runs the smoke ablation: the module's other quick tests reuse its output)."""
    runs = planned(smoke)
    assert len(runs) == 8 * SMOKE.seeds  # NAD + L_pgm is one variant of both ablations
    results = [load_result(r.result_path, r.fingerprint) for r in runs]
    assert all(results)
    for result in results:
        assert [p["step"] for p in result["curve"]["eval"]] == SMOKE.eval_steps() == [1, 2]
        assert [int(p["step"]) for p in result["curve"]["train"]] == [1, 2]
        assert set(result["final"]["mean"]) >= {m for m, *_ in METRICS}
    text = (smoke / "report.md").read_text()
    for ablation in ABLATIONS.values():
        section = text.split(f"## {ablation.title}")[1].split("\n## ")[0]
        for metric, label, *_ in METRICS:
            table = section.split(f"### {label}")[1].split("###")[0]
            for row in ablation.rows:
                assert f"| {row.label} |" in table and f"({SMOKE.seeds}) |" in table.split(f"| {row.label} |")[1].split("\n")[0]
        assert section.count("| holds |") + section.count("| reversed |") + section.count("not resolved") == 3 * (len(ablation.rows) - 1)
        assert (smoke / f"curves_{ablation.name}.png").stat().st_size > 10_000
    report = json.loads((smoke / "report.json").read_text())
    assert report["runs_done"] == len(runs) and len(report["runs"]) == len(runs)
    calls = [json.loads(line) for line in (smoke / "calls.jsonl").read_text().splitlines()]
    assert len(calls) == 1 and calls[0]["finished"] == len(runs)


def _digest(folder: Path) -> str:
    return hashlib.sha256(b"".join(p.read_bytes() for p in sorted(folder.rglob("result.json")))).hexdigest()


@pytest.fixture
def no_plots(monkeypatch):
    """The report without its PNGs (the end-to-end test checks those): a figure takes seconds to draw."""
    from surge.ablation import report

    monkeypatch.setattr(report, "plot_curves", lambda *args: None)


def test_a_rerun_retrains_no_finished_run(smoke, monkeypatch, capsys, no_plots):
    before = _digest(smoke)
    monkeypatch.setattr(runs_module, "execute_run", lambda *a, **k: pytest.fail("a finished run was trained again"))
    assert ablate("--out", smoke) == 0
    assert "0 to train" in capsys.readouterr().out and _digest(smoke) == before


def test_list_and_report_only_read_the_files(smoke, tmp_path, capsys, no_plots):
    out = tmp_path / "copy"
    shutil.copytree(smoke, out)
    assert ablate("--out", out, "--list") == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 8 * SMOKE.seeds and all(" done " in line for line in lines)
    run = next(r for r in planned(out) if r.variant.key == "vit" and r.seed == 1)
    result = json.loads(run.result_path.read_text())
    result["final"]["mean"]["abs_rel_glob"] = result["final"]["synthetic-heldout"]["abs_rel_glob"] = 9.87
    run.result_path.write_text(json.dumps(result))
    assert ablate("--out", out, "--report-only") == 0
    glob_table = (out / "report.md").read_text().split("### AbsRel_glob")[1].split("###")[0]
    other = json.loads(next(r for r in planned(out) if r.variant.key == "vit" and r.seed == 0).result_path.read_text())
    mean = 100 * (9.87 + other["final"]["synthetic-heldout"]["abs_rel_glob"]) / 2
    assert f"| ViT | {mean:.2f} ± " in glob_table


def test_bad_arguments_are_refused_by_name(tmp_path, capsys):
    assert ablate("--out", tmp_path, "--surface-weight", "curvature=1") == 2
    assert "curvature" in capsys.readouterr().err
    assert ablate("--out", tmp_path, "--surface-weight", "gm=0") == 2
    assert "gm=0" in capsys.readouterr().err
    assert ablate("--out", tmp_path, "--eval-data", tmp_path / "missing") == 2
    assert "missing" in capsys.readouterr().err
    assert ablate("--out", tmp_path, "--surface-weight", "pgm=inf") == 2
    assert "pgm=inf must be a finite number > 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ablate("--out", tmp_path, "--seeds", "0")
    assert "argument --seeds: must be an int >= 1, got 0" in capsys.readouterr().err
    for minutes in ("0", "-1", "nan", "inf"):  # 0 was "no limit", a negative limit trained nothing and exited 0
        with pytest.raises(SystemExit):
            ablate("--out", tmp_path, "--time-limit", minutes)
        assert f"argument --time-limit: must be a finite number > 0, got {float(minutes)}" in capsys.readouterr().err


def test_every_variant_builds_at_both_scales_and_conv_stack_is_the_smaller_conv_head():
    sizes = {}
    for key, variant in VARIANTS.items():
        for scale in (SMOKE, FULL):
            model = SurGe.from_config(model_config(variant, scale))
            sizes[scale.name, variant.decoder] = sum(p.numel() for p in model.points_head.parameters())
        image = torch.rand(1, 3, SMOKE.image_side, SMOKE.image_side + 6)
        assert model_config(variant, SMOKE)["num_tokens_range"] == [SMOKE.num_tokens] * 2
        out = SurGe.from_config(model_config(variant, SMOKE))(image, num_tokens=SMOKE.num_tokens)["points"]
        assert out.shape == (1, SMOKE.image_side, SMOKE.image_side + 6, 3) and torch.isfinite(out).all()
    assert sizes["full", "ConvStack"] < sizes["full", "ConvStackL"]
    assert sizes["full", "NAD"] > sizes["full", "ConvStack"]


def test_a_fresh_model_is_redrawn_until_it_aligns_with_a_positive_scale():
    from surge.train.config import config_from_dict
    from surge.train.trainer import Trainer

    for seed in range(12):
        run = plan_runs([VARIANTS["nad-no-surface"]], SMOKE.with_overrides(seeds=seed + 1), DataSpec(), Path("/nonexistent"))[-1]
        trainer = Trainer(config_from_dict({**run.config, "output_dir": "/nonexistent"}))
        state = torch.get_rng_state()
        attempt = choose_initialisation(trainer)
        assert torch.equal(torch.get_rng_state(), state)
        if attempt:
            break
    else:
        pytest.fail("twelve seeds, and not one initialisation started mirrored")

    source = trainer.sources[0]
    samples = [source.sample(i, SMOKE.image_side, SMOKE.image_side) for i in range(min(8, len(source)))]
    image, gt, mask = (torch.stack([s[k] for s in samples]) for k in ("image", "points", "mask"))

    def positive_share(model) -> float:
        with torch.no_grad():
            pred = model(image, num_tokens=SMOKE.num_tokens)["points"]
        return float((global_point_loss(pred, gt, mask, align_resolution=8)[1] > 0).float().mean())

    assert positive_share(trainer.model) >= 0.5
    torch.manual_seed(run.seed)
    assert positive_share(SurGe.from_config(run.config["model"])) < 0.5  # the seed's own draw was mirrored


def _numbers(result: dict) -> tuple:
    train = [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in result["curve"]["train"]]
    return result["final"], train, result["curve"]["eval"]


@pytest.mark.slow
def test_identical_variants_with_identical_seeds_give_identical_numbers(tmp_path):
    twins = [Variant("twin-a", "NAD"), VARIANTS["convstack-l"], Variant("twin-b", "NAD")]
    runs = plan_runs(twins, SMOKE.with_overrides(seeds=1), DataSpec(), tmp_path)
    results = [execute_run(run, RunClock(None), progress=lambda _: None) for run in runs]
    assert runs[0].config == runs[2].config and runs[0].folder != runs[2].folder
    assert _numbers(results[0]) == _numbers(results[2])
    assert _numbers(results[0])[0] != _numbers(results[1])[0]


@pytest.mark.slow
def test_a_changed_loss_weight_changes_only_that_variant(tmp_path):
    assert ablate("--out", tmp_path / "a", "--ablation", "loss", "--seeds", "1") == 0
    assert ablate("--out", tmp_path / "b", "--ablation", "loss", "--seeds", "1", "--surface-weight", "gm=3") == 0
    a = {r["variant"]["key"]: r for r in json.loads((tmp_path / "a" / "report.json").read_text())["runs"]}
    b = {r["variant"]["key"]: r for r in json.loads((tmp_path / "b" / "report.json").read_text())["runs"]}
    assert sorted(a) == sorted(b) == ["nad", "nad-gm", "nad-no-surface", "nad-normal"]
    for key in a:
        if key == "nad-gm":
            assert a[key]["fingerprint"] != b[key]["fingerprint"] and b[key]["variant"]["surface_weight"] == 3.0
            assert _numbers(a[key])[0] != _numbers(b[key])[0]
        else:
            assert a[key]["fingerprint"] == b[key]["fingerprint"] and _numbers(a[key]) == _numbers(b[key])


class _OneChunkClock(RunClock):
    """Lets one training chunk start, then reports that the deadline has come."""

    def __init__(self):
        super().__init__(deadline=None)
        self.calls = 0

    def fits(self, variant, steps, evaluates):
        self.calls += 1
        return self.calls == 1


@pytest.mark.slow
def test_an_interrupted_run_resumes_to_the_uninterrupted_numbers(tmp_path):
    straight, interrupted = (plan_runs([VARIANTS["nad"]], SMOKE.with_overrides(seeds=1), DataSpec(), tmp_path / name)[0]
                             for name in ("straight", "interrupted"))
    expected = execute_run(straight, RunClock(None), progress=lambda _: None)
    assert execute_run(interrupted, _OneChunkClock(), progress=lambda _: None) is None
    assert not interrupted.result_path.exists()
    assert (interrupted.folder / "train" / "checkpoints" / "step_0000001").is_dir()
    assert list(json.loads((interrupted.folder / "curve.json").read_text())["eval"]) == ["1"]
    resumed = execute_run(interrupted, RunClock(None), progress=lambda _: None)
    assert _numbers(resumed) == _numbers(expected)
    assert resumed["init_attempt"] == expected["init_attempt"]


@pytest.mark.slow
def test_an_interrupted_ablation_keeps_its_finished_runs(tmp_path, monkeypatch):
    calls = []
    real = runs_module.execute_run

    def interrupt_the_second(run, clock, **options):
        calls.append(run.name)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(run, clock, **options)

    monkeypatch.setattr(runs_module, "execute_run", interrupt_the_second)
    with pytest.raises(KeyboardInterrupt):
        ablate("--out", tmp_path, "--ablation", "loss", "--seeds", "1")
    first = calls[0]
    monkeypatch.setattr(runs_module, "execute_run", lambda run, clock, **o: calls.append(run.name) or real(run, clock, **o))
    assert ablate("--out", tmp_path, "--ablation", "loss", "--seeds", "1") == 0
    assert first not in calls[2:] and len(calls[2:]) == 3
    assert [json.loads(line)["finished"] for line in (tmp_path / "calls.jsonl").read_text().splitlines()] == [1, 3]


@pytest.mark.slow
def test_moge_format_folders_for_training_and_evaluation(tmp_path, capsys):
    from surge.data.moge_format import write_benchmark
    from surge.data.synthetic import render_scene

    train = write_benchmark(tmp_path / "train" / "scenes", [render_scene(500 + i, 40, 40) for i in range(4)])
    held_out = write_benchmark(tmp_path / "eval" / "iBims-1", [render_scene(900 + i, 40, 40) for i in range(2)])
    out = tmp_path / "out"
    assert ablate("--out", out, "--train-data", train, "--eval-data", tmp_path / "eval", "--ablation", "loss", "--seeds", "1") == 0
    results = json.loads((out / "report.json").read_text())["runs"]
    assert len(results) == 4
    for result in results:
        assert [s["kind"] for s in result["config"]["data"]["sources"]] == ["moge"]
        assert list(result["final"]) == ["iBims-1", "mean"]
    assert (out / "report.md").read_text().count("| paper iBims-1 |") == 3
    assert ablate("--out", out, "--train-data", tmp_path / "eval", "--eval-data", held_out, "--ablation", "loss") == 2
    assert "must not be trained on" in capsys.readouterr().err


@pytest.mark.slow
def test_torchrun_two_processes_run_the_ablation(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29519", "-m", "surge.train",
               "ablate", "--smoke", "--out", str(tmp_path), "--ablation", "loss", "--seeds", "1", "--device", "cpu", "--threads", "1"]
    done = subprocess.run(command, env=env, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    results = json.loads((tmp_path / "report.json").read_text())["runs"]
    assert len(results) == 4 and all(r["world_size"] == 2 for r in results)


def test_calls_record_the_command_as_typed(monkeypatch):
    """``python -m surge.train ablate`` runs ``surge/train/__main__.py``: the record names the module,
    not the file's path; the console script keeps its name."""
    import types

    from surge.ablation import command

    main = types.ModuleType("__main__")
    main.__spec__ = types.SimpleNamespace(name="surge.train.__main__")
    monkeypatch.setitem(sys.modules, "__main__", main)
    monkeypatch.setattr(sys, "argv", ["/some/where/surge/train/__main__.py", "ablate", "--out", "runs/a b"])
    assert command._invocation() == ["python", "-m", "surge.train", "ablate", "--out", "runs/a b"]
    main.__spec__ = None
    monkeypatch.setattr(sys, "argv", ["/usr/local/bin/surge", "ablate"])
    assert command._invocation() == ["surge", "ablate"]
