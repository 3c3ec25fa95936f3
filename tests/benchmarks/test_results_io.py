"""benchmarks/results_io.py: every result file carries its command and the machine, CPU model included."""

from __future__ import annotations

import json

from benchmarks.results_io import cpu_model, write_results


def test_results_name_the_command_and_the_cpu(tmp_path):
    path = write_results("demo", {"rows": [{"a": 1}]}, "| a |", rows=[{"a": 1}], out_dir=tmp_path)
    payload = json.loads(path.read_text())
    assert payload["machine"]["cpu"] == cpu_model() and cpu_model().strip()  # speeds differ between CPUs
    assert payload["rows"] == [{"a": 1}] and (tmp_path / "demo.csv").read_text().splitlines() == ["a", "1"]
    md = (tmp_path / "demo.md").read_text()
    assert md.startswith(f"<!-- made by: {payload['command']} -->") and md.rstrip().endswith("| a |")
