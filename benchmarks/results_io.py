"""Writing benchmark results: JSON + CSV + Markdown under the top-level ``results/`` (``RESULTS``), atomically,
with the command."""
from __future__ import annotations

import csv
import json
import os
import platform
import sys
import time
from pathlib import Path

from carlalite_env.atomic import atomic_path, write_text

RESULTS = Path(__file__).resolve().parents[1] / "results"  # the canonical result tables; data, apart from the code


def command_line() -> str:
    return " ".join(["python", "-m", _module_name()] + sys.argv[1:])


def _module_name():
    p = Path(sys.argv[0]).resolve()
    try:
        rel = p.relative_to(Path(__file__).resolve().parents[1]).with_suffix("")
        return ".".join(rel.parts)
    except ValueError:
        return p.stem


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo; else platform.processor()): speeds differ between CPU models of
    the same core count (a 2-core Intel Xeon and a 2-core AMD EPYC), so every result names its CPU."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or "unknown"


def machine() -> dict:
    return {"python": platform.python_version(), "machine": platform.machine(), "cpu": cpu_model(),
            "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d %H:%M:%S")}


def write_results(name: str, payload: dict, markdown: str, rows: list[dict] | None = None, out_dir: Path = RESULTS):
    """payload -> name.json; markdown -> name.md (with the command heading it); rows -> name.csv."""
    payload = {"command": command_line(), "machine": machine(), **payload}
    write_text(out_dir / f"{name}.json", json.dumps(payload, indent=1, default=float) + "\n")
    md = f"<!-- made by: {payload['command']} -->\n\nCommand: `{payload['command']}`\n\n{markdown}\n"
    write_text(out_dir / f"{name}.md", md)
    if rows:
        with atomic_path(out_dir / f"{name}.csv") as tmp, open(tmp, "w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=list(rows[0]))
            wr.writeheader()
            wr.writerows(rows)
    return out_dir / f"{name}.json"
