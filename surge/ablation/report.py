"""The ablation report, computed from the runs' result JSON files only (never from memory), so that it
can be regenerated at any time (``surge ablate --report-only``) and always says what the files say.

``OUT/report.md``: per ablation and metric a table of mean +- spread over seeds per data set (the
paper's number beside ours where a data set is one of the paper's), then each row's gap to the
paper's best row with a verdict; ``OUT/curves_<ablation>.png``: learning curves (training loss terms
every variant shares, held-out metrics); ``OUT/report.json``: the aggregates and every run's JSON.

Spread is the sample standard deviation over seeds. A gap (row minus reference, so positive means
the reference is better: every metric here is lower-is-better) is *resolved* only when it exceeds
the larger of the two rows' spreads; otherwise it is "not resolved at this scale", not a result.
"""

from __future__ import annotations

import datetime
import json
import math
from pathlib import Path
from typing import Any

from .paper import paper_table, paper_value
from .runs import Run, load_result
from .variants import Ablation

__all__ = ["METRICS", "build_report", "write_report", "verdict", "summarize"]

REPORT_FORMAT = "surge-ablation-report/1"
# (key in the metrics, name, unit, factor to the unit) in the paper's order: local, normals, global
METRICS = (("abs_rel_loc", "AbsRel_loc", "%", 100.0), ("mae_normal", "MAE_normal", "deg", 1.0),
           ("abs_rel_glob", "AbsRel_glob", "%", 100.0))
SHARED_LOSS_TERMS = ("glob", "loc4", "loc16")


def summarize(values: list[float]) -> dict[str, Any]:
    values = [v for v in values if v is not None and math.isfinite(v)]
    n = len(values)
    mean = sum(values) / n if n else math.nan
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else math.nan
    return {"mean": mean, "std": std, "n": n, "values": values}


def verdict(gap: float, spread: float, seeds: int) -> str:
    if seeds < 2 or not math.isfinite(spread):
        return "no spread (one seed)"
    if not math.isfinite(gap) or abs(gap) <= spread:
        return "not resolved at this scale"
    return "holds" if gap > 0 else "reversed"


def _datasets(results: list[dict]) -> list[str]:
    names: list[str] = []
    for result in results:
        for name in result["final"]:
            if name != "mean" and name not in names:
                names.append(name)
    return names + (["mean"] if len(names) > 1 else [])


def _row_results(ablation: Ablation, runs: list[Run], results: dict[str, dict]) -> dict[str, dict[int, dict]]:
    """row label -> seed -> result, for the runs of that row's variant that are done."""
    by_row = {}
    for row in ablation.rows:
        by_row[row.label] = {run.seed: results[run.fingerprint] for run in runs
                             if run.variant == row.variant and run.fingerprint in results}
    return by_row


def _aggregate(ablation: Ablation, by_row: dict[str, dict[int, dict]], datasets: list[str]) -> dict:
    rows = {}
    for row in ablation.rows:
        seeds = by_row[row.label]
        rows[row.label] = {
            "variant": row.variant.key,
            "seeds": sorted(seeds),
            "metrics": {d: {m: summarize([r["final"].get(d, {}).get(m, math.nan) for r in seeds.values()])
                            for m, *_ in METRICS} for d in datasets},
        }
    gaps = []
    where = datasets[-1] if datasets else None  # "mean" over data sets, or the only one
    reference = by_row[ablation.reference]
    for row in ablation.rows:
        if row.label == ablation.reference or where is None:
            continue
        for metric, *_ in METRICS:
            ours, ref = rows[row.label]["metrics"][where][metric], rows[ablation.reference]["metrics"][where][metric]
            gap = ours["mean"] - ref["mean"]
            spread = max(ours["std"], ref["std"]) if ours["n"] > 1 and ref["n"] > 1 else math.nan
            per_seed = [by_row[row.label][s]["final"].get(where, {}).get(metric, math.nan)
                        - reference[s]["final"].get(where, {}).get(metric, math.nan)
                        for s in sorted(set(by_row[row.label]) & set(reference))]
            gaps.append({"row": row.label, "metric": metric, "dataset": where, "gap": gap, "spread": spread,
                         "per_seed": per_seed, "verdict": verdict(gap, spread, min(ours["n"], ref["n"]))})
    return {"rows": rows, "gaps": gaps, "datasets": datasets}


def build_report(ablations: list[Ablation], runs: list[Run], calls: list[dict] | None = None) -> dict:
    """The report's content from the runs' result files (missing or invalid ones count as not done)."""
    results = {}
    for run in runs:
        result = load_result(run.result_path, run.fingerprint)
        if result is not None:
            results[run.fingerprint] = result
    report = {"format": REPORT_FORMAT, "generated": datetime.date.today().isoformat(),
              "runs_planned": len(runs), "runs_done": len(results), "calls": calls or [], "ablations": {}}
    for ablation in ablations:
        mine = [run for run in runs if any(run.variant == row.variant for row in ablation.rows)]
        by_row = _row_results(ablation, mine, results)
        datasets = _datasets([r for seeds in by_row.values() for r in seeds.values()])
        report["ablations"][ablation.name] = {
            "title": ablation.title, "reference": ablation.reference,
            "runs_planned": len(mine), "runs_done": sum(len(s) for s in by_row.values()),
            **_aggregate(ablation, by_row, datasets),
        }
    report["runs"] = [results[run.fingerprint] for run in runs if run.fingerprint in results]
    return report


# ---------------------------------------------------------------------------------------- markdown


def _cell(stats: dict, factor: float) -> str:
    if stats["n"] == 0:
        return "-"
    mean = f"{factor * stats['mean']:.2f}"
    spread = f" ± {factor * stats['std']:.2f}" if stats["n"] > 1 else ""
    return f"{mean}{spread} ({stats['n']})"


def _metric_table(name: str, ablation: Ablation, content: dict, metric: str, label: str, unit: str, factor: float) -> list[str]:
    datasets = content["datasets"]
    header, columns = [ablation.row_header], []
    for dataset in datasets:
        header.append(dataset)
        columns.append(("ours", dataset))
        if any(paper_value(name, metric, row.label, dataset) is not None for row in ablation.rows):
            header.append(f"paper {dataset}")
            columns.append(("paper", dataset))
    lines = [f"### {label} ({unit}), lower is better", "", "| " + " | ".join(header) + " |",
             "|" + " --- |" * len(header)]
    for row in ablation.rows:
        cells = [row.label]
        for kind, dataset in columns:
            if kind == "ours":
                cells.append(_cell(content["rows"][row.label]["metrics"][dataset][metric], factor))
            else:
                value = paper_value(name, metric, row.label, dataset)
                cells.append("-" if value is None else f"{value:.2f}")
        lines.append("| " + " | ".join(cells) + " |")
    table = paper_table(name, metric)
    if table and not any(kind == "paper" for kind, _ in columns):
        lines += ["", f"The paper's numbers for this metric are its {table}; none of those data sets is evaluated here."]
    return lines + [""]


def _gap_table(ablation: Ablation, content: dict) -> list[str]:
    if not content["gaps"]:
        return []
    where = content["gaps"][0]["dataset"]
    lines = [f"### Gaps to {ablation.reference} ({where}; gap = row - {ablation.reference}, positive: "
             f"{ablation.reference} better)", "",
             f"| {ablation.row_header} | metric | gap | spread | per-seed gaps | verdict |", "|" + " --- |" * 6]
    units = {m: (label, unit, factor) for m, label, unit, factor in METRICS}
    for gap in content["gaps"]:
        label, unit, factor = units[gap["metric"]]
        spread = f"{factor * gap['spread']:.2f}" if math.isfinite(gap["spread"]) else "-"
        per_seed = ", ".join(f"{factor * g:+.2f}" for g in gap["per_seed"]) or "-"
        value = f"{factor * gap['gap']:+.2f}" if math.isfinite(gap["gap"]) else "-"
        lines.append(f"| {gap['row']} | {label} ({unit}) | {value} | {spread} | {per_seed} | {gap['verdict']} |")
    return lines + [""]


def _runs_table(report: dict) -> list[str]:
    lines = ["## Runs", "", "| run | seed | device | processes | train s | eval s | parameters (encoder / decoder) |",
             "|" + " --- |" * 7]
    for result in report["runs"]:
        p = result["parameters"]
        lines.append(f"| {result['variant']['key']} | {result['seed']} | {result['device']} | {result['world_size']} | "
                     f"{result['train_seconds']:.1f} | {result['eval_seconds']:.1f} | {p['encoder']:,} / {p['points_head']:,} |")
    total = sum(r["train_seconds"] + r["eval_seconds"] for r in report["runs"])
    lines += ["", f"Training and evaluation of the finished runs: {total:.0f} s in all."]
    if report["calls"]:
        lines += ["", "| call | date | command | wall s | runs finished |", "|" + " --- |" * 5]
        for i, call in enumerate(report["calls"], 1):
            lines.append(f"| {i} | {call['date']} | `{call['command']}` | {call['wall_seconds']:.0f} | {call['finished']} |")
        lines += ["", f"Wall time over all calls: {sum(c['wall_seconds'] for c in report['calls']):.0f} s."]
    return lines + [""]


def to_markdown(report: dict, ablations: list[Ablation]) -> str:
    lines = ["# Ablation report", "",
             f"Generated {report['generated']} from the runs' result files; {report['runs_done']} of "
             f"{report['runs_planned']} runs done. Cells: mean ± sample standard deviation over seeds (seeds). "
             "A gap within the larger spread is not resolved at this scale.", ""]
    for ablation in ablations:
        content = report["ablations"][ablation.name]
        lines += [f"## {content['title']}", "", f"{content['runs_done']} of {content['runs_planned']} runs done.", "",
                  f"![learning curves](curves_{ablation.name}.png)", ""]
        if not content["datasets"]:
            lines += ["No run of this ablation has finished yet.", ""]
            continue
        for metric, label, unit, factor in METRICS:
            lines += _metric_table(ablation.name, ablation, content, metric, label, unit, factor)
        lines += _gap_table(ablation, content)
    return "\n".join(lines + _runs_table(report))


# ------------------------------------------------------------------------------------------ curves


def _mean_band(series: list[list[tuple[int, float]]]):
    """Steps present in every series, with mean, min and max over them."""
    common = sorted(set.intersection(*(set(s for s, _ in one) for one in series))) if series else []
    values = [[dict(one)[s] for one in series] for s in common]
    return common, [sum(v) / len(v) for v in values], [min(v) for v in values], [max(v) for v in values]


def plot_curves(report: dict, ablation: Ablation, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = {(r["variant"]["key"], r["seed"]): r for r in report["runs"]}
    panels = [("train", term, f"training L_{term}") for term in SHARED_LOSS_TERMS] + \
             [("eval", m, f"held-out {label} ({unit})") for m, label, unit, _ in METRICS]
    figure, axes = plt.subplots(2, 3, figsize=(13, 7))
    figure.subplots_adjust(left=0.05, right=0.98, bottom=0.08, top=0.88, wspace=0.22, hspace=0.35)
    for axis, (kind, key, title) in zip(axes.flat, panels):
        factor = next((f for m, _, _, f in METRICS if m == key), 1.0)
        for row in ablation.rows:
            series = []
            for (variant, _), result in sorted(runs.items()):
                if variant != row.variant.key:
                    continue
                if kind == "train":
                    one = [(int(p["step"]), p[key]) for p in result["curve"]["train"] if key in p]
                else:
                    one = [(p["step"], factor * p["metrics"]["mean"][key]) for p in result["curve"]["eval"]
                           if key in p["metrics"].get("mean", {})]
                if one:
                    series.append(one)
            steps, mean, low, high = _mean_band(series)
            if steps:
                line, = axis.plot(steps, mean, label=row.label, marker="o" if kind == "eval" else None, linewidth=1)
                axis.fill_between(steps, low, high, color=line.get_color(), alpha=0.2)
        axis.set_title(title, fontsize=9)
        axis.set_xlabel("step")
        data = [y for line in axis.get_lines() for y in line.get_ydata()]
        if kind == "train" and data and min(data) > 0:
            axis.set_yscale("log")
    handles, labels = next((hl for hl in (a.get_legend_handles_labels() for a in axes.flat) if hl[0]), ([], []))
    if handles:
        figure.legend(handles, labels, loc="upper center", ncol=len(labels), fontsize=9)
    figure.suptitle(f"{ablation.title}: mean over seeds, band min-max", y=0.995, fontsize=10)
    figure.savefig(path, dpi=100)
    plt.close(figure)


def write_report(root: Path, ablations: list[Ablation], runs: list[Run], calls: list[dict] | None = None,
                 plots: bool = True) -> Path:
    """Writes report.md, report.json and (with ``plots``) one curves PNG per ablation into ``root``;
    returns report.md."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    report = build_report(ablations, runs, calls)
    (root / "report.json").write_text(json.dumps(report, indent=1))
    for ablation in ablations if plots else ():
        plot_curves(report, ablation, root / f"curves_{ablation.name}.png")
    path = root / "report.md"
    path.write_text(to_markdown(report, ablations) + "\n")
    return path
