"""Pre-training benchmarks: DINO, VPR and supervised training throughput, and a table of finished runs.

    python -m benchmarks.pretraining throughput [--presets lite] [--steps 8]
        -> results/pretraining_throughput.{json,md}
    python -m benchmarks.pretraining runs RUN_DIR [RUN_DIR ...] [--docs]
        -> results/pretraining_runs.{json,csv,md}; with --docs also docs/pretraining_*.png
    python -m benchmarks.pretraining knn --pool runs/pool_real --encoder random --encoder dino=PATH ...
        -> results/pretraining_knn.{json,csv,md}: DINO's k-NN monitor on every encoder, so a DINO
           run's monitor figure can be read against the random encoder and the other methods

Throughput is model compute only (random tensors in place of decoded, augmented frames,
pretraining/throughput.py): DINO's two global views through teacher and student plus the local views through
the student, against one supervised view of the same backbone at the global crop size. The runs table is
read from each run folder (log.csv, checkpoint.pth's config, encoder.pth), never typed in; each run's
encoder is loaded with agents.make_encoder to show it plugs into an agent.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from benchmarks.results_io import RESULTS, cpu_model, write_results
from carlalite_env.cli import REQUIRED, option, parse_command
from pretraining.dino.train import DINO_METHODS

DOCS = Path(__file__).resolve().parents[1] / "docs"


def throughput(presets: list[str], *, steps: int, warmup: int) -> Path:
    from pretraining.dino.train import PRESETS
    from pretraining.throughput import measure_throughput

    torch.set_num_threads(1)  # the project's CPU convention: one torch thread beside the other jobs
    rows = []
    for name in presets:
        p = PRESETS[name]
        r = measure_throughput(arch=p["arch"], image_size=p["global_size"], local_size=p["local_size"],
                               batch_size=p["batch_size"], n_local_crops=p["n_local_crops"], out_dim=p["out_dim"],
                               hidden_dim=p["hidden_dim"], bottleneck_dim=p["bottleneck_dim"],
                               use_bn_in_head=p.get("use_bn_in_head", False), steps=steps, warmup=warmup, device="auto")
        rows.append({"preset": name, "torch_threads": torch.get_num_threads(), **r})
        print(rows[-1], flush=True)
    md = ["Training steps of the three methods on the same backbone at the DINO preset's global crop size, "
          f"medians of {steps} interleaved steps after {warmup} warm-up steps each; model compute only "
          "(no data loading or augmentation). DINO: 2 global + the local views per image, teacher and EMA; "
          "VPR: a tuple of query, positive and 5 negatives per query (batch 8 queries, its presets' size); "
          f"supervised: one view per image. CPU: {cpu_model()} ({os.cpu_count()} cores).", "",
          "| preset | arch | global/local px | local crops | batch | K | device | DINO img/s | DINO views/s | "
          "supervised img/s | DINO / supervised | VPR queries/s | VPR img/s | VPR img/s / supervised |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['preset']} | {r['arch']} | {r['image_size']}/{r['local_size']} | {r['n_local_crops']} | "
                  f"{r['batch_size']} | {r['out_dim']} | {r['device']} ({r['torch_threads']} thread) | "
                  f"{r['dino_images_per_s']:.1f} | {r['dino_views_per_s']:.1f} | {r['supervised_images_per_s']:.1f} | "
                  f"{r['dino_vs_supervised']:.2f} | {r['vpr_queries_per_s']:.1f} | {r['vpr_images_per_s']:.1f} | "
                  f"{r['vpr_images_per_s'] / r['supervised_images_per_s']:.2f} |")
    return write_results("pretraining_throughput", {"rows": rows}, "\n".join(md), rows=rows)


def _read_log(run: Path) -> list[dict]:
    with open(run / "log.csv", newline="") as f:
        return list(csv.DictReader(f))


def _config(run: Path) -> dict:
    from agents.encoders import load_encoder_checkpoint

    return load_encoder_checkpoint(run / "encoder.pth")["meta"].get("config", {})


def _method(run: Path) -> str:
    from agents.encoders import load_encoder_checkpoint

    return load_encoder_checkpoint(run / "encoder.pth")["method"]


def held_out_majority_share(cfg: dict) -> float | None:
    """Share of the held-out frames in the training drives' most common scene class: the accuracy of always
    predicting it, the floor beside k-NN / supervised accuracy. Re-derives the run's split (same pool, seed
    and held-out fraction as pretraining.dino / pretraining.supervised); None for an ImageFolder run."""
    import numpy as np

    from pretraining.labels import scene_class
    from pretraining.pool import ImagePool, split_by_episode

    if not cfg.get("pool"):
        return None
    pool = ImagePool(cfg["pool"])
    tr, ho = split_by_episode(pool, held_out_fraction=cfg["held_out_fraction"], rng=np.random.default_rng(cfg["seed"]))
    labels = np.asarray([scene_class(r) for r in pool.records])
    return float(np.mean(labels[ho] == np.bincount(labels[tr]).argmax()))


def summarise_run(run: Path) -> dict:
    """One row of the runs table, from the run folder alone."""
    from agents.encoders import load_encoder_checkpoint, make_encoder

    rows = _read_log(run)
    ckpt = load_encoder_checkpoint(run / "encoder.pth")
    cfg, method = ckpt["meta"].get("config", {}), ckpt["method"]
    enc = make_encoder(method, ckpt["arch"], weights=run / "encoder.pth")  # loads as an agent would
    steps = [r for r in rows if r["loss"]]
    # Wall time: the logged step times (images of a step / images_per_s), which include the monitors run
    # between steps; images of a step: batch (DINO, supervised) or batch x (query + positive + negatives) (VPR).
    images = cfg["batch_size"] * (2 + cfg["n_negatives"] if method == "vpr" else 1)
    loss = [float(r["loss"]) for r in steps]
    n = max(1, min(10, len(loss) // 5))
    out = {"run": str(run), "method": method, "arch": ckpt["arch"], "steps": len(steps),
           "loss_first": sum(loss[:n]) / n, "loss_last": sum(loss[-n:]) / n, "loss_window": n,
           "encoder_loads": f"make_encoder({method!r}, {ckpt['arch']!r}) -> {sum(p.numel() for p in enc.parameters())} params"}
    if method in DINO_METHODS:
        knn = [(int(r["step"]), float(r["knn_acc"])) for r in rows if r["knn_acc"]]
        out.update(knn_first=knn[0][1], knn_last=knn[-1][1], majority_share=held_out_majority_share(cfg), images=f"{cfg['global_size']}/{cfg['local_size']} px",
                   teacher_entropy_first=float(steps[0]["teacher_entropy"]), teacher_entropy_last=float(steps[-1]["teacher_entropy"]),
                   teacher_prototypes_last=int(steps[-1]["teacher_prototypes"]), teacher_std_last=float(steps[-1]["teacher_std"]))
    elif method == "vpr":
        rec = [r for r in rows if r["recall@1"]]
        out.update({f"R@{k}_first": float(rec[0][f"recall@{k}"]) for k in (1, 5, 10)})
        out.update({f"R@{k}_last": float(rec[-1][f"recall@{k}"]) for k in (1, 5, 10)})
        out["images"] = f"{cfg['image_size']} px"
    else:
        acc = [r for r in rows if r["held_out_acc"]]
        out.update(acc_first=float(acc[0]["held_out_acc"]), acc_last=float(acc[-1]["held_out_acc"]),
                   bacc_last=float(acc[-1]["held_out_balanced_acc"]), majority_share=held_out_majority_share(cfg), images=f"{cfg['image_size']} px")
    out["train_wall_s"] = sum(images / float(r["images_per_s"]) for r in steps)
    return out


def _share(r: dict) -> str:
    return "n/a" if r.get("majority_share") is None else f"{r['majority_share']:.3f}"


def runs_table(runs: list[Path], *, docs: bool, name: str = "pretraining_runs", out_dir: Path = RESULTS,
               docs_dir: Path = DOCS) -> Path:
    rows = [summarise_run(r) for r in runs]
    md = ["Read from each run folder (log.csv, encoder.pth). Loss: mean of the first / last `loss_window` logged "
          "steps. Wall: sum of the logged step times (includes the monitors run between steps, not start-up). Majority class: "
          "share of the held-out frames in the training drives' most common scene class (always predicting it).", "",
          "| run | method | arch | images | steps | loss first -> last | monitor first -> last | wall [s] | encoder |",
          "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["method"] in DINO_METHODS:
            mon = (f"k-NN {r['knn_first']:.3f} -> {r['knn_last']:.3f} (majority class {_share(r)}); h(P_t) {r['teacher_entropy_first']:.2f} -> "
                   f"{r['teacher_entropy_last']:.2f}, {r['teacher_prototypes_last']} prototypes, std {r['teacher_std_last']:.3f}")
        elif r["method"] == "vpr":
            mon = "R@1/5/10 " + "/".join(f"{r[f'R@{k}_first']:.3f}" for k in (1, 5, 10)) + " -> " + \
                  "/".join(f"{r[f'R@{k}_last']:.3f}" for k in (1, 5, 10))
        else:
            mon = (f"held-out acc {r['acc_first']:.3f} -> {r['acc_last']:.3f} (balanced {r['bacc_last']:.3f}; "
                   f"majority class {_share(r)})")
        md.append(f"| {r['run']} | {r['method']} | {r['arch']} | {r['images']} | {r['steps']} | "
                  f"{r['loss_first']:.3f} -> {r['loss_last']:.3f} | {mon} | {r['train_wall_s']:.0f} | {r['encoder_loads']} |")
    if docs:
        _figures(runs, docs_dir=docs_dir)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    return write_results(name, {"rows": rows}, "\n".join(md), rows=[{k: r.get(k, "") for k in keys} for r in rows], out_dir=out_dir)


def _figures(runs: list[Path], *, docs_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    docs_dir.mkdir(parents=True, exist_ok=True)
    by_method: dict[str, list[Path]] = {}
    for r in runs:
        by_method.setdefault(_method(r), []).append(r)
    for run in [first for m in DINO_METHODS for first in by_method.get(m, [])[:1]]:
        rows = _read_log(run)
        fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(15, 3.8))
        st = [r for r in rows if r["loss"]]
        x = [int(r["step"]) for r in st]
        for col, lab in (("loss", "loss (eq. 5)"), ("teacher_entropy", "h(P_t), batch"), ("kl", "KL(P_t || P_s)")):
            a1.plot(x, [float(r[col]) for r in st], label=lab, lw=1)
        a1.set_xlabel("step"); a1.set_ylabel("nats"); a1.legend(); a1.grid(alpha=0.3)
        a1.set_title("DINO loss = h(P_t) + KL (training batches)")
        ln_k = math.log(int(_config(run)["out_dim"]))
        mon = [r for r in rows if r.get("heldout_entropy")]
        if mon:  # runs before the held-out statistics existed have none
            xm = [int(r["step"]) for r in mon]
            a2.plot(xm, [float(r["heldout_entropy"]) for r in mon], marker="o", label="h(P_t) per image")
            a2.plot(xm, [float(r["heldout_mean_entropy"]) for r in mon], marker="s", label="h(mean P_t)")
        a2.axhline(ln_k, color="grey", ls="--", lw=1, label=f"ln K = {ln_k:.2f} (uniform)")
        a2.set_ylim(0, ln_k * 1.08); a2.legend(); a2.grid(alpha=0.3); a2.set_xlabel("step"); a2.set_ylabel("nats")
        a2.set_title("teacher targets on held-out drives: collapse check")
        kn = [(int(r["step"]), float(r["knn_acc"])) for r in rows if r["knn_acc"]]
        a3.plot(*zip(*kn), marker="o", label="k-NN accuracy")
        share = held_out_majority_share(_config(run))
        if share is not None:
            a3.axhline(share, color="grey", ls="--", lw=1, label=f"majority class {share:.3f}")
        a3.legend()
        a3.set_xlabel("step"); a3.set_ylabel("accuracy"); a3.grid(alpha=0.3)
        a3.set_title("weighted 20-NN, held-out drives (16 scene classes)")
        fig.suptitle(str(run)); fig.tight_layout(); fig.savefig(docs_dir / f"pretraining_{_method(run)}_curves.png", dpi=100); plt.close(fig)
    for run in by_method.get("vpr", [])[:1]:
        rows = [r for r in _read_log(run) if r["recall@1"]]
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for k in (1, 5, 10):
            ax.plot([int(r["epoch"]) for r in rows], [float(r[f"recall@{k}"]) for r in rows], marker="o", label=f"R@{k}")
        ax.set_xlabel("epoch (0: before training)"); ax.set_ylabel("recall"); ax.grid(alpha=0.3); ax.legend()
        ax.set_title(f"VPR Recall@K: held-out drives (queries) vs training drives (database)\n{run}", fontsize=9)
        fig.tight_layout(); fig.savefig(docs_dir / "pretraining_vpr_recall.png", dpi=100); plt.close(fig)
    sup_runs = by_method.get("supervised", [])[:1] + by_method.get("supervised_scene", [])[:1]
    if sup_runs:
        fig, axes = plt.subplots(1, len(sup_runs), figsize=(6 * len(sup_runs), 3.6), squeeze=False)
    for ax, run in zip(axes[0] if sup_runs else [], sup_runs):
        rows = [r for r in _read_log(run) if r["held_out_acc"]]
        for col in ("held_out_acc", "held_out_balanced_acc"):
            ax.plot([float(r["epoch"]) for r in rows], [float(r[col]) for r in rows], marker="o", label=col)
        ax.set_xlabel("epoch"); ax.set_ylabel("accuracy"); ax.grid(alpha=0.3); ax.legend()
        share = held_out_majority_share(_config(run))
        if share is not None:
            ax.axhline(share, color="grey", ls="--", lw=1, label=f"majority class {share:.3f}")
            ax.legend()
        what = "scene classes, held-out drives" if _method(run) == "supervised_scene" else "image classes, held-out images"
        ax.set_title(f"{_method(run)}: {what}\n{run}", fontsize=9)
    if sup_runs:
        fig.tight_layout(); fig.savefig(docs_dir / "pretraining_supervised_accuracy.png", dpi=100); plt.close(fig)


def knn_table(o: "KnnOptions") -> Path:
    """The DINO run's own k-NN monitor (pretraining/dino/train.py: weighted k-NN on the scene class, bank = the
    training drives, queries = the held-out drives, the same split, sizes and cap) for each encoder."""
    import numpy as np
    from torch.utils.data import DataLoader

    from benchmarks.representation import parse_encoder_spec
    from pretraining import common
    from pretraining.dino.train import DINOConfig, build_datasets

    specs = [parse_encoder_spec(e) for e in o.encoder]
    torch.set_num_threads(o.threads)
    source = dict(image_folder=o.image_folder) if o.image_folder else dict(pool=o.pool)
    cfg = DINOConfig(**source, eval_size=o.eval_size, knn_max_frames=o.max_frames, seed=o.seed)
    _, bank, query = build_datasets(cfg, rng=np.random.default_rng(cfg.seed))  # as a DINO run with this seed
    kw = dict(batch_size=64, num_workers=0)
    rows = []
    for spec in specs:
        enc = spec.build(arch=o.arch, random_seed=o.random_seed).eval()
        if spec.recalibrate_bn:  # the random_bn control: BatchNorm statistics of the bank frames, no weight learnt
            common.recalibrate_bn(enc, DataLoader(bank, **kw))
        bf, by = common.extract_features(enc, DataLoader(bank, **kw), device="cpu")
        qf, qy = common.extract_features(enc, DataLoader(query, **kw), device="cpu")
        row = {"encoder": spec.name, "method": spec.method,
               "path": "" if spec.method == "random" else spec.weights_path(o.arch)}
        for k in o.k:
            row[f"knn_k{k}"] = round(common.knn_accuracy(bf, by, qf, qy, k=k, temperature=o.temperature), 4)
        rows.append(row)
        print(row, flush=True)
    majority = float((qy == torch.bincount(by).argmax()).float().mean())
    ks = list(o.k)
    md = [f"# DINO's k-NN monitor on every encoder ({o.arch}, {o.eval_size} px)", "",
          (f"Weighted k-NN (T = {o.temperature}) on the classes of the image folder `{o.image_folder}`, bank = "
           f"{len(bank)} images, queries = {len(query)} others (split seed {o.seed}: the split a DINO run on that "
           f"folder with that seed monitors on). Majority class of the queries: {majority:.4f}."
           if o.image_folder else
           f"Weighted k-NN (T = {o.temperature}) on the pooled frames' scene class (light ahead x junction x vehicle "
           f"close: pretraining/labels.py), bank = {len(bank)} frames of the training drives, queries = {len(query)} "
           f"frames of the held-out drives of `{o.pool}` (split seed {o.seed}: the split a DINO run with that seed "
           f"monitors on). Majority class of the queries: {majority:.4f}."), "",
          ("`random_bn`: the random init with its BatchNorm statistics re-estimated on the bank images, no weight "
           "learnt (pretraining.common.recalibrate_bn)." if any(s.recalibrate_bn for s in specs) else ""), "",
          "| encoder | method | " + " | ".join(f"k-NN k={k}" for k in ks) + " | weights |",
          "|---|---|" + "---|" * len(ks) + "---|"]
    md += [f"| {r['encoder']} | {r['method']} | " + " | ".join(f"{r[f'knn_k{k}']:.4f}" for k in ks)
           + f" | {r['path'] or 'random init'} |" for r in rows]
    payload = {"options": {f: getattr(o, f) for f in o.__dataclass_fields__}, "majority": majority,
               "bank": len(bank), "queries": len(query), "rows": rows}
    return write_results(o.name, payload, "\n".join(md), rows=rows)


@dataclass(frozen=True, kw_only=True)
class KnnOptions:
    encoder: tuple[str, ...] = option(REQUIRED, "a row, repeatable: random | random_bn | METHOD (its shipped file) | METHOD=PATH | "
                                      "NAME=METHOD:PATH",
                                      repeat=True)
    pool: str = option("runs/pool_real", "image pool (python -m pretraining.collect) the DINO run trained on")
    image_folder: str | None = option(None, "instead of --pool: an ImageFolder root (e.g. the fractal classes), "
                                            "split as a DINO run on it splits")
    name: str = option("pretraining_knn", "results name: writes results/NAME.{json,csv,md}")
    arch: str = option("resnet18", "backbone of every encoder")
    eval_size: int = option(72, "eval image size (DINOConfig.eval_size)")
    max_frames: int = option(2000, "cap of the bank and query sets (DINOConfig.knn_max_frames); a pool only: an "
                                   "image folder uses every image, as a DINO run on it does")
    seed: int = option(0, "split seed (DINOConfig.seed)")
    k: tuple[int, ...] = option((20, 1), "k values (DINO eval_knn uses 20)")
    temperature: float = option(0.07, "vote temperature")
    random_seed: int = option(0, "init seed of the random encoder")
    threads: int = option(2, "torch threads")


@dataclass(frozen=True, kw_only=True)
class ThroughputOptions:
    presets: tuple[str, ...] = option(("lite",), "DINO presets whose sizes to time")
    steps: int = option(8, "timed steps of each (medians)")
    warmup: int = option(2, "untimed steps of each first")


@dataclass(frozen=True, kw_only=True)
class RunsOptions:
    runs: tuple[str, ...] = option(REQUIRED, "run folders (each with log.csv and encoder.pth)", positional=True)
    docs: bool = option(False, "also write docs/pretraining_*.png from the first run of each method")
    name: str = option("pretraining_runs", "results file name under results/")


def main(argv: list[str] | None = None) -> None:
    command, a = parse_command(
        {"throughput": (ThroughputOptions, "DINO vs supervised images/s of the same backbone, one run"),
         "runs": (RunsOptions, "table of finished pre-training runs (and --docs figures)"),
         "knn": (KnnOptions, "DINO's k-NN monitor on every encoder given")},
        prog="python -m benchmarks.pretraining", description=__doc__, argv=argv)
    if command == "throughput":
        print(throughput(list(a.presets), steps=a.steps, warmup=a.warmup))
    elif command == "knn":
        print(knn_table(a).with_suffix(".md").read_text())
    else:
        print(runs_table([Path(r) for r in a.runs], docs=a.docs, name=a.name))


if __name__ == "__main__":
    main()
