"""The study end to end: encoders -> shared demonstrations -> DAgger per method and mode -> Leaderboard -> report.

    python -m benchmarks.study --preset smoke                 # every stage at tiny sizes (minutes, 2 CPU cores)
    python -m benchmarks.study --preset lite --dry-run        # each stage's estimated time from measured rates
    python -m benchmarks.study --preset lite --measure-rates  # measure the rates --dry-run reads (minutes)
    python -m benchmarks.study --preset lite                  # the same command after a kill resumes
    python -m benchmarks.study --preset lite --weights dino=runs/dino_lite/encoder.pt,vpr=runs/vpr_lite/encoder.pt

Stages (benchmarks/study_presets.py has their settings), each in the run folder ``--out`` (runs/study_<preset>):

    encoders-H             which f_E each method gets: the shipped file (make_encoder(method, arch)), a
                           ``--weights METHOD=PATH``, or the seeded random init; the preset's extra methods
                           (imagenet, supervised_scene, ...) join when their weights file exists
    demos-H                round-0 coach demonstrations, collected ONCE and shared by every method (the same
                           frames: a controlled comparison), on the train split only, with recovery noise on the
                           executed action while the label stays the coach's (agents/cilrs/recovery.py)
    dagger-METHOD-MODE-H   DAgger rounds 0..R with the coach correcting (agents/cilrs/dagger.py); a round's kept
                           frames are capped at frame_cap_fraction x demo_frames (Roach: ~20 % per round).
                           frozen: f_E fixed, features cached once per frame (agents/cilrs/frozen.py); finetune:
                           f_E trained (the paper)
    eval-METHOD-MODE-H     every round's agent on split eval (train towns, eval weathers: the paper's "train town
                           & weather") and test ("new town & weather"), busy traffic, batched lockstep
                           (benchmarks.leaderboard run folders); per-round curves on ``curve_routes`` routes,
                           the last round and the best one (chosen on the eval split's curve DS, never on test)
                           on ``final_routes`` (all 76 when None)
    ceilings-H             the autopilot and the coach: the committed results files, or rerun at this scale
    report                 results/study_<preset>/: Tables 3-4 in the paper's format, DS and
                           infractions/km, Figs 1-2, the paper's numbers, a verdict (rewritten at every run)

Caching: a stage's folder is named by a hash of its config (upstream stages' hashes included); a finished stage
(DONE.json) with the same hash is skipped; a changed config runs again into a new folder. Stages write
atomically and long ones resume from their own shards / epoch checkpoints / episode rows, so a killed run loses
at most the episode or epoch in flight. Every training stage refuses test towns/routes/weathers
(agents/cilrs/conditions.py).

Arithmetic and threads: train_precision and eval_precision "auto" (the presets' default) are bf16 where the CPU
has bf16 units (amx_bf16 or avx512_bf16 in its flags) and fp32 elsewhere, resolved when a stage starts and kept
in its record (agents/hardware.py); the training stages use every core unless --threads says otherwise.

Modules, one job each: benchmarks/study_engine.py (stage cache, locks, clock, archive), study_pipeline.py (the
stages: Study), study_report.py (tables, figures, verdict), study_rates.py (rates, dry run), study_presets.py
(settings); this file is the CLI.
"""
from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional, Sequence

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from agents.hardware import default_threads
from benchmarks.results_io import RESULTS
from benchmarks.study_engine import CLOCK_EVERY_S, StageEngine, config_hash, portable
from benchmarks.study_pipeline import ARCHIVE_ROOT, Study
from benchmarks.study_presets import PRESETS, StudyPreset
from benchmarks.study_rates import dry_run, episode_steps_estimate, estimate, measure_rates
from benchmarks.study_report import (BC_LABEL, BC_SUFFIX, SPLIT_TITLE, best_over_rounds, last_round_summary,
                                     make_verdict, write_curves_report, write_figures, write_report)
from carlalite_env.atomic import write_text
from carlalite_env.cli import option, parse_settings

__all__ = ["ARCHIVE_ROOT", "BC_LABEL", "BC_SUFFIX", "CLOCK_EVERY_S", "RATES_NAME", "SPLIT_TITLE", "StageEngine",
           "Study", "StudyOptions", "apply_settings", "best_over_rounds", "config_hash", "dry_run",
           "episode_steps_estimate", "estimate", "last_round_summary", "main", "make_verdict", "measure_rates",
           "parse_weights", "portable", "write_curves_report", "write_figures", "write_report"]

RATES_NAME = "study_rates_{preset}.json"


def parse_weights(text: str) -> Dict[str, str]:
    """'dino=a.pt,vpr=b.pt' -> {"dino": "a.pt", "vpr": "b.pt"} (methods checked against ENCODER_METHODS)."""
    from agents.encoders import ENCODER_METHODS

    out: Dict[str, str] = {}
    for part in filter(None, (p.strip() for p in (text or "").split(","))):
        method, sep, path = part.partition("=")
        if not sep or not path:
            raise ValueError(f"--weights takes METHOD=PATH[,METHOD=PATH...], got {part!r}")
        if method not in ENCODER_METHODS or method == "random":
            raise ValueError(f"--weights method {method!r}; valid: {[m for m in ENCODER_METHODS if m != 'random']}")
        if not Path(path).is_file():
            raise FileNotFoundError(f"--weights {method}={path}: no such file")
        out[method] = path
    return out



# ------------------------------------------------------------------------------------------------ CLI

@dataclass(frozen=True)
class StudyOptions:
    """Options of python -m benchmarks.study."""

    preset: str = option("smoke", f"study scale: {' | '.join(PRESETS)} (benchmarks/study_presets.py)")
    out: str = option("", "run folder (empty: runs/study_<preset>, or its home preset's); rerun the same command "
                          "to resume")
    weights: str = option("", "METHOD=PATH[,METHOD=PATH]: encoder checkpoints instead of the shipped "
                              "agents/encoder_weights/<method>_<arch>.pth")
    report_dir: str = option("", "where the report goes (empty: results/study_<preset>)")
    dry_run: bool = option(False, "print each stage's estimated time from the measured rates and exit")
    measure_rates: bool = option(False, "measure the rates --dry-run uses (short probes, minutes) and exit")
    threads: Optional[int] = option(None, "torch CPU threads of the stages that train or collect, and of "
                                          "--measure-rates (None: OMP_NUM_THREADS where set, else every core the "
                                          "process may run on); 1 leaves the other cores to a job beside the study. "
                                          "Evaluation workers run one thread each either way (--set workers=N)")
    set: tuple[str, ...] = option((), "KEY=VALUE: change one setting of the preset (repeatable; tuples comma-separated), "
                                      "e.g. --set modes=frozen,finetune --set train_precision=bf16; the preset is then "
                                      "named <preset>-custom (its own run folder and report)", repeat=True)

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"preset={self.preset!r}; valid: {list(PRESETS)}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1 (or left out: every core), got {self.threads}")


def apply_settings(preset: StudyPreset, settings: Sequence[str]) -> StudyPreset:
    """``preset`` with KEY=VALUE settings applied, each parsed by the type of the preset's current value."""
    if not settings:
        return preset
    kw: Dict[str, Any] = parse_settings(preset, settings)
    kw.setdefault("name", f"{preset.name}-custom")
    kw.setdefault("home", "")  # a custom preset gets its own run folder and archive
    return preset.with_overrides(**kw)


def main(argv: Optional[Sequence[str]] = None):
    from carlalite_env.cli import build_parser

    # carlalite_env/cli.py's parser from the options dataclass; --preset is a plain field here (it picks a
    # StudyPreset, not a set of flag values), so the flags given are applied directly
    args = vars(build_parser(StudyOptions, prog="python -m benchmarks.study", description=__doc__,
                             presets=None).parse_args(argv))
    o = StudyOptions(**{k: v for k, v in args.items() if v is not None})
    preset = apply_settings(PRESETS[o.preset], o.set)
    # a custom preset's sizes are its base preset's; a preset with a home shares that one's
    # on another device than the preset's own (e.g. full on a CPU) the rates are a file of their own
    home = PRESETS[o.preset].home_name
    rates_path = RESULTS / RATES_NAME.format(preset=home if preset.device == PRESETS[home].device
                                             else f"{home}-{preset.device}")
    command = "python -m benchmarks.study " + " ".join(argv if argv is not None else sys.argv[1:])
    threads = default_threads() if o.threads is None else o.threads
    if o.measure_rates:
        rates = {"command": command, **measure_rates(preset, threads=threads)}
        write_text(rates_path, json.dumps(rates, indent=1) + "\n")
        print(json.dumps(rates, indent=1))
        return rates
    if o.dry_run:
        return dry_run(preset, rates_path=rates_path, threads=threads)
    study = Study(preset=preset, out=o.out or f"runs/study_{preset.home_name}", weights=parse_weights(o.weights),
                  report_dir=o.report_dir or None, command=command, threads=threads)
    report = study.run()
    print("\n".join(report["verdict"]))
    return report


if __name__ == "__main__":
    main()
