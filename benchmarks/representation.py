"""The representation table: how well FROZEN encoder features predict driving facts (pretraining/probes.py).

    python -m benchmarks.representation collect --out runs/probe_data --frames-per-domain 4000
        autopilot drives in busy traffic, train domain (train routes and weathers) and test domain (test
        towns/routes and weathers), labelled frames at 72x128; rerun the same command to resume
    python -m benchmarks.representation table --data runs/probe_data --encoder random \
            --encoder dino=runs/dino/encoder.pth --encoder frac=supervised:runs/sup_frac/encoder.pth \
            --out results/representation
        -> representation.{json,csv,md}: one row per encoder; each probe on the held-out train drives and on
        the test domain (mean +- std over probe seeds), place-recognition Recall@1/5 per domain, and the gate

``--encoder`` forms: ``random`` (make_encoder("random", seed=--random-seed), the control), ``random_bn`` (the
same init with its BatchNorm statistics re-estimated on --bn-pool frames, no weight learnt:
pretraining.common.recalibrate_bn), ``METHOD=PATH``
(the row is named after the method) or ``NAME=METHOD:PATH`` (two files of one method in two rows), METHOD one
of agents.encoders.ENCODER_METHODS. Features are cached per (encoder file sha256, data) under DATA/features.

Gate: an encoder passes when it beats ``random`` on every driving probe of its own (train) domain by more than
the seed spread, i.e. mean - mean_random > std + std_random for light, hazard, junction (balanced accuracy)
and the coach's acc and steer (R^2).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import shlex
import sys
from pathlib import Path
from typing import Any, Sequence

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from carlalite_env.cli import REQUIRED, option, parse_command  # noqa: E402
from carlalite_env.config import DEFAULT_CONFIG, TRAFFIC  # noqa: E402
from carlalite_env.digest import file_sha256  # noqa: E402

PROG = "python -m benchmarks.representation"
CLASSIFIERS = ("light", "hazard", "junction")
REGRESSORS = ("acc", "steer")
GATE_COLUMNS = (*CLASSIFIERS, *(f"{t}_r2" for t in REGRESSORS))


@dataclasses.dataclass(frozen=True, kw_only=True)
class CollectOptions:
    """Options of ``collect``."""

    out: str = option("runs/probe_data", "probe data folder (created or topped up)")
    frames_per_domain: int = option(4000, "frames each domain (train, test) should hold at the end")
    frame_skip: int = option(5, "keep every k-th 10 Hz step (neighbouring frames are near duplicates)")
    max_drive_steps: int = option(800, "env steps per drive at most (80 s)")
    traffic: str = option(DEFAULT_CONFIG["traffic"], "traffic density (the default is the benchmark's)", choices=tuple(TRAFFIC))
    seed: int = option(1000, "seed of routes, weathers and resets; the pre-training pool uses 0")
    image_size: tuple[int, int] = option((72, 128), "H W of the stored frames (cv2 INTER_AREA from 144x256)")
    coach: str = option("", "coach file labelling the actions; empty: the shipped agents/coach/checkpoints/coach.zip")


@dataclasses.dataclass(frozen=True, kw_only=True)
class TableOptions:
    """Options of ``table`` (plus the repeated --encoder)."""

    data: str = option("runs/probe_data", "probe data folder written by collect")
    out: str = option("results/representation", "output path prefix: writes PREFIX.{json,csv,md}")
    arch: str = option("resnet18", "backbone of every encoder (agents.encoders.ARCHS)")
    random_seed: int = option(0, "init seed of the random encoder(s) (make_encoder('random', seed=...))")
    seeds: int = option(3, "probe seeds 0..n-1 (each draws the fit subsample and the init)")
    subsample: float = option(0.8, "share of the fit drives each probe seed fits on (the rest picks the L2)")
    held_out_fraction: float = option(0.3, "share of each train town's drives held out for scoring")
    batch_size: int = option(64, "feature extraction batch")
    threads: int = option(1, "torch threads (1 leaves the other core of a 2-core CPU to other jobs)")
    bn_pool: str = option("runs/pool_real", "image pool whose training drives re-estimate random_bn's BatchNorm "
                                            "statistics (the pre-training pool: python -m pretraining.collect)")


@dataclasses.dataclass(frozen=True, kw_only=True)
class EncoderSpec:
    """One table row: its name, the make_encoder method and the checkpoint (None for random); ``recalibrate_bn``
    re-estimates the BatchNorm statistics on pre-training frames first (the ``random_bn`` control)."""

    name: str
    method: str
    path: str | None = None
    recalibrate_bn: bool = False

    def build(self, *, arch: str, random_seed: int):
        """The row's encoder as make_encoder gives it (BatchNorm recalibration, for random_bn, is the caller's:
        it needs frames). No path: the shipped file (or, for imagenet, torchvision's local file)."""
        from agents.encoders import make_encoder

        if self.method == "random":
            return make_encoder("random", arch, seed=random_seed)
        return make_encoder(self.method, arch, self.path)

    def weights_path(self, arch: str) -> str:
        """The file the row's encoder is loaded from (its checkpoint, else what make_encoder loads by default)."""
        from agents.encoders import default_weights_path

        if self.path:
            return self.path
        path = default_weights_path(self.method, arch)
        try:  # tables name the shipped file as the repository does, not by the checkout's absolute path
            return str(path.relative_to(Path.cwd()))
        except ValueError:
            return str(path)


def parse_encoder_spec(text: str) -> EncoderSpec:
    """``random`` | ``random_bn`` | ``METHOD`` (the shipped file) | ``METHOD=PATH`` | ``NAME=METHOD:PATH`` |
    ``NAME=random`` | ``NAME=random_bn`` -> EncoderSpec."""
    from agents.encoders import ENCODER_METHODS

    forms = "random, random_bn, METHOD (its shipped file), METHOD=PATH, NAME=METHOD:PATH, NAME=random or NAME=random_bn"
    if "=" not in text:
        if text in ("random", "random_bn"):
            return EncoderSpec(name=text, method="random", recalibrate_bn=text == "random_bn")
        if text in ENCODER_METHODS:
            return EncoderSpec(name=text, method=text)
        raise ValueError(f"--encoder {text!r}: use {forms}; METHOD one of {list(ENCODER_METHODS)}")
    name, rest = text.split("=", 1)
    head, sep, tail = rest.partition(":")
    if rest in ("random", "random_bn"):
        if not name:
            raise ValueError(f"--encoder {text!r}: a row needs a name ({forms})")
        return EncoderSpec(name=name, method="random", recalibrate_bn=rest == "random_bn")
    elif sep and head in ENCODER_METHODS:
        method, path = head, tail
    elif name in ENCODER_METHODS:
        method, path = name, rest
    else:
        raise ValueError(f"--encoder {text!r}: use {forms}; METHOD one of {list(ENCODER_METHODS)}")
    if not name or (method != "random" and not path):
        raise ValueError(f"--encoder {text!r}: a row needs a name and, unless random, a checkpoint path ({forms})")
    if method == "random" and path:
        raise ValueError(f"--encoder {text!r}: random takes no checkpoint")
    return EncoderSpec(name=name, method=method, path=path)


def encoder_features(spec: EncoderSpec, store: Any, *, arch: str, random_seed: int, batch_size: int,
                     bn_pool: str | None = None, progress: bool = True) -> tuple[dict, str]:
    """({domain: (N, D) features}, cache key), from DATA/features when this (encoder, data) was encoded before."""
    import torch

    from agents.encoders import atomic_torch_save

    if spec.method != "random" and not Path(spec.weights_path(arch)).is_file():
        spec.build(arch=arch, random_seed=random_seed)  # raises make_encoder's message: which file, how to make it
    key = (f"random-{arch}-seed{random_seed}" if spec.method == "random"
           else f"{spec.method}-{arch}-{file_sha256(spec.weights_path(arch))[:16]}")
    if spec.recalibrate_bn:  # the pool's records name it: a pool rebuilt under the same folder is another key
        key = f"random_bn-{arch}-seed{random_seed}-{Path(bn_pool).name}-{_pool_fingerprint(bn_pool)[:12]}"
    cache = store.root / "features" / f"{key}_{store.fingerprint()[:16]}.pt"
    if cache.is_file():
        obj = torch.load(cache, map_location="cpu", weights_only=True)
        return {k: obj[k] for k in ("train", "test")}, key
    from pretraining.probes import encode_store

    encoder = spec.build(arch=arch, random_seed=random_seed)
    if spec.recalibrate_bn:
        from pretraining.common import recalibrate_bn

        recalibrate_bn(encoder, calibration_loader(bn_pool, batch_size=batch_size))
    feats = encode_store(encoder, store, batch_size=batch_size, progress=progress)
    atomic_torch_save({"train": feats["train"], "test": feats["test"], "encoder": key}, cache)
    return feats, key


def _pool_fingerprint(pool: str | None) -> str:
    """sha256 of a pool's pool.json and shard records (pretraining/pool.py layout; not the image bytes)."""
    root = Path(pool or "")
    if not (root / "pool.json").is_file():
        raise FileNotFoundError(f"random_bn needs the pre-training pool --bn-pool {pool!r}; build it with python -m "
                                "pretraining.collect (pretraining/README.md, 'Pool')")
    h = hashlib.sha256((root / "pool.json").read_bytes())
    for f in sorted(root.glob("shard_*.json")):
        h.update(f.read_bytes())
    return h.hexdigest()


def calibration_loader(pool: str, *, batch_size: int, max_frames: int = 2000, seed: int = 0):
    """The frames ``random_bn`` re-estimates its BatchNorm statistics on: those a DINO run on ``pool`` with this
    seed trains on and k-NN-monitors as its bank (training drives, capped at ``max_frames``), full 72 px frames.
    encoder_features has checked the pool exists (_pool_fingerprint)."""
    import numpy as np
    from torch.utils.data import DataLoader

    from pretraining.dino.train import DINOConfig, build_datasets

    cfg = DINOConfig(pool=pool, eval_size=72, knn_max_frames=max_frames, seed=seed)
    bank = build_datasets(cfg, rng=np.random.default_rng(seed))[1]
    return DataLoader(bank, batch_size=batch_size, num_workers=0)


def gate(row: dict, control: dict | None, columns: Sequence[str] = GATE_COLUMNS) -> str:
    """'pass (k/n)' when the row beats the control on every train-domain driving probe in ``columns`` by more
    than the summed seed std; 'fail (k/n)' otherwise; 'control' for the control row itself."""
    if control is None:
        return "n/a (no random row)"
    if row is control:
        return "control"
    beats = 0
    for c in columns:
        m, s, mr, sr = (row[f"{c}_train_mean"], row[f"{c}_train_std"], control[f"{c}_train_mean"],
                        control[f"{c}_train_std"])
        beats += int(all(map(math.isfinite, (m, s, mr, sr))) and m - mr > s + sr)
    return f"{'pass' if beats == len(columns) else 'fail'} ({beats}/{len(columns)})"


def table(opts: TableOptions, encoders: Sequence[EncoderSpec], *, command: str, progress: bool = True) -> Path:
    import torch

    from benchmarks.results_io import write_results
    from pretraining.probes import ProbeStore, describe, evaluate_probes, place_recall

    names = [e.name for e in encoders]
    if not encoders or len(set(names)) != len(names):
        raise ValueError(f"give one --encoder per row, with distinct names; got {names}")
    if opts.seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {opts.seeds}")
    torch.set_num_threads(opts.threads)
    store = ProbeStore(opts.data)
    frames = {d: store.frames(d) for d in ("train", "test")}
    data = describe(store)
    rows, details = [], {}
    for spec in encoders:
        feats, key = encoder_features(spec, store, arch=opts.arch, random_seed=opts.random_seed,
                                      batch_size=opts.batch_size, bn_pool=opts.bn_pool, progress=progress)
        res = evaluate_probes(feats, frames, seeds=tuple(range(opts.seeds)), subsample=opts.subsample,
                              held_out_fraction=opts.held_out_fraction, progress=progress)
        recall = {"train": place_recall(feats["train"], frames["train"], query_drives=res["held_out_drives"]),
                  "test": place_recall(feats["test"], frames["test"],
                                       query_drives=sorted({f.drive for f in frames["test"]}))}
        row: dict[str, Any] = {"encoder": spec.name, "method": spec.method,
                               "path": "" if spec.method == "random" else spec.weights_path(opts.arch),
                               "features": key}
        s = res["summary"]
        for domain in ("train", "test"):
            for task in CLASSIFIERS:
                for stat in ("mean", "std"):
                    row[f"{task}_{domain}_{stat}"] = s[task][domain]["balanced_accuracy"][stat]
            for t in REGRESSORS:
                for metric in ("r2", "mae"):
                    for stat in ("mean", "std"):
                        row[f"{t}_{metric}_{domain}_{stat}"] = s["action"][domain][f"{t}_{metric}"][stat]
            for k in (1, 5):
                row[f"R@{k}_{domain}"] = recall[domain][f"R@{k}"]
            row[f"recall_queries_{domain}"] = recall[domain]["queries"]
        rows.append(row)
        details[spec.name] = {"probes": res, "recall": recall}
    control = next((r for r, e in zip(rows, encoders) if e.method == "random" and not e.recalibrate_bn), None)
    for r in rows:
        r["gate"] = gate(r, control)
        r["gate_classification"] = gate(r, control, CLASSIFIERS)
    payload = {"command": command, "options": dataclasses.asdict(opts), "data": data,
               "encoders": [dataclasses.asdict(e) for e in encoders], "rows": rows,
               "details": {n: {"per_seed": d["probes"]["per_seed"], "fit_drives": d["probes"]["fit_drives"],
                               "held_out_drives": d["probes"]["held_out_drives"], "recall": d["recall"]}
                           for n, d in details.items()}}
    out = Path(opts.out)
    return write_results(out.name, payload, markdown(rows, data, opts, details), rows=rows, out_dir=out.parent)


def _cell(row: dict, col: str, p: int = 3) -> str:
    m, s = row[f"{col}_mean"], row[f"{col}_std"]
    return "n/a" if not math.isfinite(m) else f"{m:.{p}f} +- {s:.{p}f}"


def _num(v: float, p: int = 3) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.{p}f}"


def markdown(rows: list[dict], data: dict, opts: TableOptions, details: dict) -> str:
    first = next(iter(details.values()))["probes"]
    lines = [
        "# Representation table: linear probes on frozen encoder features", "",
        f"Probes are fit on {len(first['fit_drives'])} train-domain drives ({opts.subsample:.0%} of them per "
        f"seed, the rest pick the L2) and scored on {len(first['held_out_drives'])} held-out train-domain drives "
        "(**train**: train towns, train weathers) and on every test-domain drive (**test**: test towns/routes, "
        f"test weathers). Mean +- std over {opts.seeds} probe seeds. light / hazard / junction: balanced accuracy "
        "of a logistic regression (chance 1 / classes present); acc, steer: R^2 of a ridge regression on the "
        "shipped coach's action. R@1/5: place recognition of held-out drives against the other drives of the "
        "domain (5 m, 30 deg). Gate: beats `random` on all 5 train-domain driving probes by more than the summed "
        "seed std. Gate (3): the same on light, hazard and junction only, since one frame's pooled features "
        "barely give the coach's action, which also depends on the command, the speed and the route that the "
        "probe does not see (the best train-domain R^2 of any row here: acc "
        f"{max(r['acc_r2_train_mean'] for r in rows):.3f}, steer {max(r['steer_r2_train_mean'] for r in rows):.3f})."
        + (" `random_bn` is the same random init with its BatchNorm statistics re-estimated on 2000 "
                       f"frames of the pre-training pool `{opts.bn_pool}` and no weight learnt: what any pre-training "
                       "run gets for free (pretraining/README.md, 'BatchNorm statistics')."
                       if any(r["features"].startswith("random_bn-") for r in rows) else ""), "",
        "| encoder | " + " | ".join(f"{c} {d}" for d in ("train", "test")
                                   for c in ("light", "hazard", "junction", "acc R^2", "steer R^2", "R@1", "R@5"))
        + " | gate | gate (3) |",
        "|---|" + "---|" * 16,
    ]
    for r in rows:
        cells = []
        for d in ("train", "test"):
            cells += [_cell(r, f"{t}_{d}") for t in CLASSIFIERS]
            cells += [_cell(r, f"{t}_r2_{d}") for t in REGRESSORS]
            cells += [_num(r[f"R@1_{d}"]), _num(r[f"R@5_{d}"])]
        lines.append(f"| {r['encoder']} | " + " | ".join(cells) + f" | {r['gate']} | {r['gate_classification']} |")
    lines += ["", "MAE of the coach's action (mean over seeds):", "",
              "| encoder | acc MAE train | steer MAE train | acc MAE test | steer MAE test |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['encoder']} | " + " | ".join(_num(r[f"{t}_mae_{d}_mean"]) for d in ("train", "test")
                                                         for t in REGRESSORS) + " |")
    lines += ["", "## Data", "", "| domain | frames | drives | towns | weathers | light none/green/yellow/red | "
              "hazard clear/hazard | junction road/junction | coach acc mean (std) | coach steer mean (std) | "
              "recall queries |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for d, v in data.items():
        towns = ", ".join(f"{k} {n}" for k, n in v["towns"].items())
        weathers = ", ".join(f"{k} {n}" for k, n in v["weathers"].items())
        act = v.get("action", {})
        lines.append(
            f"| {d} | {v['frames']} | {v['drives']} | {towns} | {weathers} | "
            + "/".join(str(n) for n in v["light"].values()) + " | "
            + "/".join(str(n) for n in v["hazard"].values()) + " | "
            + "/".join(str(n) for n in v["junction"].values()) + " | "
            + (f"{act['acc_mean']:.3f} ({act['acc_std']:.3f}) | {act['steer_mean']:.3f} ({act['steer_std']:.3f})"
               if act else "n/a | n/a")
            + f" | {rows[0][f'recall_queries_{d}']} |")
    return "\n".join(lines)


@dataclasses.dataclass(frozen=True, kw_only=True)
class TableCommand(TableOptions):
    """``table``'s command line: its options and the rows."""

    encoder: tuple[str, ...] = option(REQUIRED, "a row, repeatable: random | random_bn | METHOD (its shipped file) | METHOD=PATH | "
                                      "NAME=METHOD:PATH | NAME=random",
                                      repeat=True)


def _collect(o: CollectOptions) -> dict:
    from pretraining.probes import collect_probe_data, describe

    import torch

    torch.set_num_threads(1)
    coach = None
    if o.coach:
        from agents import load_coach

        coach = load_coach(o.coach)
    store = collect_probe_data(out=o.out, frames_per_domain=o.frames_per_domain, frame_skip=o.frame_skip,
                               max_drive_steps=o.max_drive_steps, traffic=o.traffic, seed=o.seed,
                               image_size=tuple(o.image_size), coach=coach)
    return describe(store)


def main(argv: Sequence[str] | None = None) -> Any:
    import json

    argv = list(sys.argv[1:] if argv is None else argv)
    command, o = parse_command(
        {"collect": (CollectOptions, "Drive the autopilot in both probe domains and store labelled 72x128 frames."),
         "table": (TableCommand, "Fit linear probes on frozen features of each encoder; write the table.")},
        prog=PROG, description=__doc__, argv=argv)
    if command == "collect":
        summary = _collect(o)
        print(json.dumps(summary, indent=1))
        return summary
    encoders = [parse_encoder_spec(e) for e in o.encoder]
    opts = TableOptions(**{f.name: getattr(o, f.name) for f in dataclasses.fields(TableOptions)})
    path = table(opts, encoders, command=f"{PROG} {shlex.join(argv)}")
    print(path.with_suffix(".md").read_text())
    return path


if __name__ == "__main__":
    main()
