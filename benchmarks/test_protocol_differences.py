"""``protocol_differences.py`` on a tiny scene: every row is produced, and the switches it measures
are the ones the protocols differ in."""

from __future__ import annotations

import dataclasses

import pytest

from benchmarks import protocol_differences as bench
from surge.metrics import PROTOCOLS


def test_switches_turn_moge_into_surge_one_field_at_a_time():
    fields = {name for switch, _ in bench.SWITCHES.values() for name in switch}
    assert fields == {f.name for f in dataclasses.fields(PROTOCOLS["moge"])} - {"name"}
    everything = {name: value for switch, _ in bench.SWITCHES.values() for name, value in switch.items()}
    assert dataclasses.replace(PROTOCOLS["moge"], name="surge", **everything) == PROTOCOLS["surge"]


@pytest.mark.slow
def test_tiny_measurement_and_table(tmp_path, capsys):
    rows = bench.measure([(20, 24)], scenes=1, holes=0.2, small_scale=1e-3, behind=0.04, resolution=8)
    assert set(rows) == {"cells", *bench.SWITCHES, "losses"}
    assert set(rows["cells"]) == {"20x24"} and 0 < rows["cells"]["20x24"][0] < 1
    # About 4 % of the depths end behind the camera: MoGe counts them as inliers.
    assert 0.02 < rows["delta1"]["depth_delta1"][0] < 0.06
    assert 1e-5 < rows["denominators"]["abs_rel_glob"][0] < 1e-1
    assert "L_glob" in rows["losses"]
    assert all(v >= 0 for quantities in rows.values() for values in quantities.values() for v in values)
    text = bench.table(rows)
    assert text.splitlines()[0] == "| difference | quantity | median | max |" and "| delta1 | depth_delta1 |" in text
    out = tmp_path / "table.md"
    args = ["--sizes", "20x24", "--scenes", "1", "--resolution", "8", "--output", str(out)]
    assert bench.main(args) == 0
    assert out.read_text() == text + "\n" and capsys.readouterr().out == text + "\n"
