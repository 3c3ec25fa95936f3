"""Writing benchmark results: JSON + CSV + Markdown under benchmarks/results/, atomically, with the command."""
from __future__ import annotations

import csv
import json
import os
import platform
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def command_line() -> str:
    return " ".join(["python", "-m", _module_name()] + sys.argv[1:])


def _module_name():
    p = Path(sys.argv[0]).resolve()
    try:
        rel = p.relative_to(Path(__file__).resolve().parents[1]).with_suffix("")
        return ".".join(rel.parts)
    except ValueError:
        return p.stem


def machine() -> dict:
    return {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


def _atomic_write(path: Path, text: str):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_results(name: str, payload: dict, markdown: str, rows: list[dict] | None = None, out_dir: Path = RESULTS):
    """payload -> name.json; markdown -> name.md (with the command heading it); rows -> name.csv."""
    payload = {"command": command_line(), "machine": machine(), **payload}
    _atomic_write(out_dir / f"{name}.json", json.dumps(payload, indent=1, default=float) + "\n")
    md = f"<!-- made by: {payload['command']} -->\n\nCommand: `{payload['command']}`\n\n{markdown}\n"
    _atomic_write(out_dir / f"{name}.md", md)
    if rows:
        tmp = out_dir / f"{name}.csv.tmp"
        with open(tmp, "w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=list(rows[0]))
            wr.writeheader()
            wr.writerows(rows)
        os.replace(tmp, out_dir / f"{name}.csv")
    return out_dir / f"{name}.json"
