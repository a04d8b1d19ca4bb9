"""The ablation report is computed from the runs' result files: hand-written results in, tables, gaps and
verdicts out, checked against statistics recomputed here; the paper's numbers appear where data sets match."""

from __future__ import annotations

import json
import math
import random
import statistics

import pytest

from surge.ablation.paper import PAPER, canonical_dataset, paper_value
from surge.ablation.report import build_report, verdict, write_report
from surge.ablation.runs import RESULT_FORMAT, DataSpec, load_result, plan_runs
from surge.ablation.scales import SMOKE
from surge.ablation.variants import ABLATIONS
from tests.seeding import fresh_seed

METRICS = ("abs_rel_loc", "mae_normal", "abs_rel_glob")


def fake_result(run, final: dict) -> dict:
    return {
        "format": RESULT_FORMAT, "variant": {"key": run.variant.key}, "seed": run.seed, "fingerprint": run.fingerprint,
        "config": run.config, "parameters": {"encoder": 10, "points_head": 20}, "device": "cpu", "world_size": 1,
        "train_seconds": 1.0, "eval_seconds": 0.5, "init_attempt": 0, "final": final,
        "curve": {"train": [{"step": 1.0, "loss": 1.0, "glob": 0.5, "loc4": 0.25},
                            {"step": 2.0, "loss": 0.5, "glob": 0.25, "loc4": 0.125}],
                  "eval": [{"step": 2, "metrics": final}]},
    }


@pytest.fixture
def planned(tmp_path):
    scale = SMOKE.with_overrides(seeds=3)
    ablation = ABLATIONS["loss"]
    runs = plan_runs([row.variant for row in ablation.rows], scale, DataSpec(), tmp_path)
    return ablation, runs


def write_fakes(runs, datasets=("synthetic-heldout",), rng=None):
    rng = rng or random.Random(fresh_seed())
    values = {}
    for run in runs:
        final = {d: {m: rng.uniform(0.05, 0.5) * (30 if m == "mae_normal" else 1) for m in METRICS} for d in datasets}
        if len(datasets) > 1:
            final["mean"] = {m: sum(final[d][m] for d in datasets) / len(datasets) for m in METRICS}
        run.result_path.parent.mkdir(parents=True, exist_ok=True)
        run.result_path.write_text(json.dumps(fake_result(run, final)))
        values[run.fingerprint] = final
    return values


def row_values(ablation, runs, values, label, dataset, metric):
    variant = ablation.row(label).variant
    return [values[r.fingerprint][dataset][metric] for r in runs if r.variant == variant]


def test_cells_are_mean_and_sample_std_over_the_seeds_in_the_files(planned, tmp_path):
    ablation, runs = planned
    values = write_fakes(runs)
    text = write_report(tmp_path, [ablation], runs, plots=False).read_text()
    for row in ablation.rows:
        v = row_values(ablation, runs, values, row.label, "synthetic-heldout", "abs_rel_loc")
        expected = f"| {row.label} | {100 * statistics.mean(v):.2f} ± {100 * statistics.stdev(v):.2f} (3) |"
        assert expected in text


def test_editing_a_result_file_changes_the_regenerated_table(planned, tmp_path):
    ablation, runs = planned
    values = write_fakes(runs)
    first = write_report(tmp_path, [ablation], runs, plots=False).read_text()
    target = next(r for r in runs if r.variant == ablation.row("L_gm").variant)
    result = json.loads(target.result_path.read_text())
    result["final"]["synthetic-heldout"]["mae_normal"] = 77.0
    target.result_path.write_text(json.dumps(result))
    values[target.fingerprint]["synthetic-heldout"]["mae_normal"] = 77.0
    second = write_report(tmp_path, [ablation], runs, plots=False).read_text()
    v = row_values(ablation, runs, values, "L_gm", "synthetic-heldout", "mae_normal")
    cell = f"| L_gm | {statistics.mean(v):.2f} ± {statistics.stdev(v):.2f} (3) |"
    assert cell in second and cell not in first
    # a broken file counts as not done, never as a number
    target.result_path.write_text("{ truncated")
    report = build_report([ablation], runs)
    assert report["runs_done"] == len(runs) - 1
    assert report["ablations"]["loss"]["rows"]["L_gm"]["metrics"]["synthetic-heldout"]["mae_normal"]["n"] == 2


def test_gaps_and_verdicts_follow_the_spread_rule(planned, tmp_path):
    ablation, runs = planned
    write_fakes(runs)
    # L_pgm (the reference) at 0.10 +- 0.01; L_gm clearly worse, L_normal within the spread, none better.
    planned_values = {"L_pgm": (0.09, 0.10, 0.11), "L_gm": (0.15, 0.16, 0.17), "L_normal": (0.095, 0.105, 0.11),
                      "none": (0.05, 0.06, 0.07)}
    for label, seeds in planned_values.items():
        for run in (r for r in runs if r.variant == ablation.row(label).variant):
            result = json.loads(run.result_path.read_text())
            result["final"]["synthetic-heldout"]["abs_rel_loc"] = seeds[run.seed]
            run.result_path.write_text(json.dumps(result))
    gaps = {(g["row"], g["metric"]): g for g in build_report([ablation], runs)["ablations"]["loss"]["gaps"]}
    for label, expected in (("L_gm", "holds"), ("L_normal", "not resolved at this scale"), ("none", "reversed")):
        gap = gaps[(label, "abs_rel_loc")]
        assert gap["verdict"] == expected
        assert gap["gap"] == pytest.approx(statistics.mean(planned_values[label]) - 0.10)
        spread = max(statistics.stdev(planned_values[label]), statistics.stdev(planned_values["L_pgm"]))
        assert gap["spread"] == pytest.approx(spread)
        assert gap["per_seed"] == pytest.approx([a - b for a, b in zip(planned_values[label], planned_values["L_pgm"])])


def test_verdict_needs_two_seeds():
    assert verdict(0.5, math.nan, 1) == "no spread (one seed)"
    assert verdict(0.5, 0.1, 2) == "holds" and verdict(-0.5, 0.1, 2) == "reversed"
    assert verdict(0.1, 0.1, 3) == "not resolved at this scale"


def test_the_papers_numbers_stand_beside_ours_where_the_data_set_matches(planned, tmp_path):
    ablation, runs = planned
    write_fakes(runs, datasets=("iBims-1", "my-scenes"))
    text = write_report(tmp_path, [ablation], runs, plots=False).read_text()
    # iBims-1 is in the paper's AbsRel_loc, MAE_normal and AbsRel_glob tables (Tables 7-9)
    assert text.count("| paper iBims-1 |") == 3 and "paper my-scenes" not in text
    loc_table = text.split("### AbsRel_loc")[1].split("###")[0]
    row = next(line for line in loc_table.splitlines() if line.startswith("| L_normal |"))
    assert f"| {PAPER['loss']['abs_rel_loc'][2]['L_normal'][1]:.2f} |" in row  # Table 7, iBims-1: 3.42
    assert "| surface loss | iBims-1 | paper iBims-1 | my-scenes | mean |" in loc_table


def test_dataset_names_match_the_papers_whatever_the_spelling():
    assert canonical_dataset("iBims-1") == canonical_dataset("IBIMS1") == canonical_dataset("ibims")
    assert paper_value("decoder", "mae_normal", "NAD", "gso") == 10.5
    assert paper_value("decoder", "abs_rel_loc", "NAD", "GSO") is None  # Table 4 has no GSO column
    assert paper_value("loss", "abs_rel_glob", "L_gm", "nyu") == 3.44
    assert paper_value("decoder", "abs_rel_glob", "NAD", "synthetic-heldout") is None


def test_load_result_refuses_another_fingerprint_or_a_bad_file(planned, tmp_path):
    _, runs = planned
    write_fakes(runs[:1])
    run = runs[0]
    assert load_result(run.result_path, run.fingerprint) is not None
    assert load_result(run.result_path, "0" * 10) is None
    result = json.loads(run.result_path.read_text())
    result["final"] = {"synthetic-heldout": {"abs_rel_loc": "n/a"}}
    run.result_path.write_text(json.dumps(result))
    assert load_result(run.result_path, run.fingerprint) is None
