"""The study's rates and dry run: time each unit of work a preset needs (a demo step, a DAgger step, a feature,
a fine-tuning frame, an evaluation step) on the machine it runs on, then estimate every stage from them. Both
follow the CPU: the precisions are resolved from its flags (agents/hardware.py) and the rates file records the
bf16 units and threads they were measured with, so a dry run on another CPU says so.

    python -m benchmarks.study --preset lite --measure-rates   # writes results/study_rates_<preset>.json
    python -m benchmarks.study --preset lite --dry-run
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

import numpy as np

from agents.hardware import Flags, bf16_units, default_threads, resolve_precision
from benchmarks.results_io import RESULTS
from benchmarks.study_presets import EVAL_SPLITS, StudyPreset


def _sync(device: str) -> None:
    import torch

    if device == "cuda":  # CUDA kernels run asynchronously: wait for them before reading the clock
        torch.cuda.synchronize()


def _train_frames_per_s(model, opt, batch: dict, *, steps: int, frames: int, bf16: bool = False,
                        device: str = "cpu", inputs: str = "camera") -> float:
    """Frames/s of ``steps`` optimiser steps of the paper's loss (lambda_S 0.05) on one fixed batch on the model's
    ``device`` (``bf16``: under bfloat16 autocast, as TrainOptions(amp=True); ``inputs``: what the batch holds,
    "camera" frames or f_E "feature"s, as agents/cilrs/data.py's LabelledFrames declare it)."""
    import torch

    from agents.cilrs.train import batch_loss

    _sync(device)
    t = time.perf_counter()
    for _ in range(steps):
        with torch.autocast(device_type=device, dtype=torch.bfloat16, enabled=bf16):
            loss = batch_loss(model, batch, 0.05, inputs=inputs)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    _sync(device)
    return steps * frames / (time.perf_counter() - t)


def measure_rates(preset: StudyPreset, *, steps: int = 60, images: int = 64, threads: Optional[int] = None,
                  log=print) -> Dict[str, Any]:
    """Short timed probes of each stage's unit of work at the preset's sizes and device, on the machine that runs
    them, with ``threads`` torch threads (None: agents.hardware.default_threads(), as the study). On CUDA (the full
    preset) the training probes run in bf16 autocast, as the study's training does there, and the evaluation probe
    runs the policy on the GPU. On a CPU the bf16 fine-tuning probe runs where bf16 is the preset's resolved
    train precision or the CPU has bf16 units (it is many times slower where they are missing)."""
    import torch

    from agents.cilrs.dagger import make_expert
    from agents.cilrs.model import CILRS, CILRSConfig, image_size_for
    from benchmarks.evaluation import CILRSPolicy, EpisodeJob, drive
    from carlalite_env.env import LeaderboardLiteEnv

    threads = default_threads() if threads is None else threads
    torch.set_num_threads(threads)
    dev = preset.device
    if dev == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"preset {preset.name} runs on CUDA, and torch sees no CUDA device: measure its rates "
                           "on the GPU machine that will run it")
    size = image_size_for(preset.image_size)
    train_precision = resolve_precision(preset.train_precision, device=dev, name="train_precision")
    eval_precision = resolve_precision(preset.eval_precision, device=dev, name="eval_precision")
    rates: Dict[str, Any] = {"preset": preset.name, "image_size": list(size), "arch": preset.arch, "device": dev,
                             "threads": threads, "bf16_units": bf16_units(), "train_precision": train_precision,
                             "load_average": list(os.getloadavg()), "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    expert = make_expert("coach")
    env = LeaderboardLiteEnv(split="train", traffic=preset.traffic, obs_keys=["camera", "speed", "command", "bev", "measurements"])
    t = time.perf_counter(); obs, _ = env.reset(seed=0, options={"route": "Town01-train-00"}); first_reset = time.perf_counter() - t
    t = time.perf_counter(); obs, _ = env.reset(seed=1, options={"route": "Town01-train-01"}); rates["reset_s"] = time.perf_counter() - t
    rates["first_reset_s"] = first_reset
    t = time.perf_counter()
    for _ in range(steps):
        obs, *_ = env.step(expert.label(env, obs))
    rates["demo_steps_per_s"] = steps / (time.perf_counter() - t)
    log(f"demo collection: {rates['demo_steps_per_s']:.1f} steps/s")
    model = CILRS(CILRSConfig(method="random", arch=preset.arch, image_size=size, seed=0, freeze="all")).to(dev)
    t = time.perf_counter()
    for _ in range(steps):
        a = model.predict({k: obs[k] for k in ("camera", "speed", "command")})[0]
        expert.label(env, obs)
        obs, *_ = env.step(a)
    rates["dagger_steps_per_s"] = steps / (time.perf_counter() - t)
    log(f"DAgger collection: {rates['dagger_steps_per_s']:.1f} steps/s")
    env.close()
    cam = torch.randint(0, 256, (images, *size, 3), dtype=torch.uint8, device=dev)
    with torch.inference_mode():
        model.encode(cam[:8])
        _sync(dev)
        t = time.perf_counter()
        feat = model.encode(cam)
        _sync(dev)
    rates["feature_img_per_s"] = images / (time.perf_counter() - t)
    log(f"feature extraction: {rates['feature_img_per_s']:.1f} img/s")
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    fb = {"feature": feat.cpu().numpy(), "speed": np.ones(images, np.float32), "command": np.full(images, 3),
          "action": np.zeros((images, 2), np.float32)}
    rates["head_frames_per_s"] = _train_frames_per_s(model, opt, fb, steps=20, frames=images, device=dev,
                                                     inputs="feature")
    log(f"head training: {rates['head_frames_per_s']:.0f} frames/s")
    ft = CILRS(CILRSConfig(method="random", arch=preset.arch, image_size=size, seed=0,
                           freeze=preset.finetune_freeze)).to(dev)
    opt = torch.optim.Adam(ft.parameters(), lr=1e-4)
    bs = preset.batch_size if dev == "cuda" else min(preset.batch_size, images)
    cam_ft = torch.randint(0, 256, (bs, *size, 3), dtype=torch.uint8)
    b = {"camera": cam_ft.numpy(), "speed": np.ones(bs, np.float32), "command": np.full(bs, 3),
         "action": np.zeros((bs, 2), np.float32)}
    cuda = dev == "cuda"  # the study trains in mixed precision there (TrainOptions.amp)
    _train_frames_per_s(ft, opt, b, steps=1, frames=bs, bf16=cuda, device=dev)  # first pass: kernels, allocator
    rates["finetune_frames_per_s"] = _train_frames_per_s(ft, opt, b, steps=3 + 7 * cuda, frames=bs, bf16=cuda, device=dev)
    log(f"finetune training{' (bf16 autocast, CUDA)' if cuda else ''}: {rates['finetune_frames_per_s']:.1f} frames/s")
    if not cuda and (train_precision == "bf16" or rates["bf16_units"]):
        _train_frames_per_s(ft, opt, b, steps=1, frames=bs, bf16=True)  # oneDNN's first bf16 pass builds its kernels
        rates["finetune_bf16_frames_per_s"] = _train_frames_per_s(ft, opt, b, steps=3, frames=bs, bf16=True)
        log(f"finetune training, bf16 autocast: {rates['finetune_bf16_frames_per_s']:.1f} frames/s")
    from agents.cilrs import save_cilrs
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = save_cilrs(model.cpu(), Path(tmp) / "agent.pt")
        policy = CILRSPolicy(path=str(path), precision=eval_precision, device=dev)
        rates["eval_precision"] = eval_precision
        n = preset.episodes_per_worker
        jobs = iter([EpisodeJob(split="train", route=f"Town01-train-0{i % 10}", seed=i, weather="ClearNoon",
                                max_episode_steps=steps) for i in range(n)])
        t = time.perf_counter()
        total = sum(row["steps"] for row in drive(policy, lambda: next(jobs, None), episodes_per_worker=n))
        rates["eval_steps_per_s_per_worker"] = total / (time.perf_counter() - t)
        rates["eval_resets_included"] = n
    log(f"batched evaluation ({preset.episodes_per_worker} episodes per worker): "
        f"{rates['eval_steps_per_s_per_worker']:.1f} steps/s per worker (resets included)")
    return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in rates.items()}


def episode_steps_estimate() -> Dict[str, float]:
    """Mean env steps of a Leaderboard episode per split, from the committed autopilot run's rows (sim_s at 10 Hz;
    a driving agent: a weak one ends earlier by deviation or later by timeout)."""
    import csv

    path = RESULTS / "leaderboard_autopilot.csv"
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    steps = lambda r: float(r["steps"]) if r.get("steps") else 10.0 * float(r["sim_s"])  # noqa: E731  (10 Hz)
    out = {s: float(np.mean([steps(r) for r in rows if r["split"] == s])) for s in ("train", "test")}
    out["eval"] = out["train"]
    return out


def estimate(preset: StudyPreset, rates: Mapping[str, Any], *, n_methods: Optional[int] = None,
             flags: Optional[Flags] = None) -> List[Dict[str, Any]]:
    """Each stage's expected hours from measured rates (results/study_rates_<preset>.json), fine-tuning at the
    precision the preset resolves to on a CPU with ``flags`` (None: this CPU's)."""

    from benchmarks.leaderboard import stratified_routes

    p = preset
    n_methods = n_methods or len(p.methods)
    n_runs = n_methods * len(p.train_seeds)  # a per-method stage runs once per training seed
    ep_steps = episode_steps_estimate()
    workers = max(1, p.workers)
    eval_rate = rates["eval_steps_per_s_per_worker"] * workers  # one worker per core
    reset = rates["reset_s"]
    cap = p.collect_max_episode_steps or ep_steps["train"]
    demo_s = p.demo_frames / rates["demo_steps_per_s"] + math.ceil(p.demo_frames / cap) * reset
    rows = [{"stage": "encoders", "hours": 0.0, "how": "loads each file once"},
            {"stage": "demos", "hours": demo_s / 3600,
             "how": f"{p.demo_frames} frames at {rates['demo_steps_per_s']:.1f} steps/s + {math.ceil(p.demo_frames / cap)} resets"}]

    def n_eval_steps(routes, seeds):
        n = 0.0
        for s in EVAL_SPLITS:
            k = len(stratified_routes(s, routes))
            n += k * len(seeds) * min(ep_steps[s], p.eval_max_episode_steps or 1e12)
        return n

    curve_steps = n_eval_steps(p.curve_routes, p.curve_seeds or p.eval_seeds) * (p.rounds + 1)
    final_steps = n_eval_steps(p.final_routes, p.eval_seeds)
    every = (p.final_routes == p.curve_routes or bool(p.eval_routes)) and not p.curve_seeds
    # each Leaderboard call starts fresh workers, and a worker builds every town it meets once (6 towns)
    build = 6 * rates.get("first_reset_s", reset)
    bf16 = resolve_precision(p.train_precision, device=p.device, flags=flags) == "bf16"
    key = "finetune_bf16_frames_per_s" if bf16 and p.device == "cpu" else "finetune_frames_per_s"
    ft_rate = rates.get(key) or rates["finetune_frames_per_s"]  # fine-tuning frames/s (bf16 autocast where set)
    for mode in p.modes:
        frames = [p.demo_frames + r * p.frame_cap for r in range(p.rounds + 1)]
        collect = p.rounds * (p.dagger_steps / rates["dagger_steps_per_s"] + math.ceil(p.dagger_steps / cap) * reset)
        # a fine-tuned round r >= 1 trains finetune_epochs instead of the round-0 epochs
        later = p.finetune_epochs if p.retrain == "finetune" else None
        if mode == "frozen":
            demo_features = p.demo_frames / rates["feature_img_per_s"]
            if len(p.train_seeds) > 1:  # the seeds share the demos' features: once per encoder
                rows.append({"stage": f"features of the demos, frozen (each of {n_methods} encoders)",
                             "hours": demo_features / 3600, "per_encoder": True,
                             "how": f"{p.demo_frames} frames at {rates['feature_img_per_s']:.0f} img/s"})
                demo_features = 0.0
            fit = demo_features + sum((later if (r and later) else p.head_epochs) * f / rates["head_frames_per_s"]
                                      for r, f in enumerate(frames))
            fit += p.rounds * p.dagger_steps * 0.5 / rates["feature_img_per_s"]  # kept frames (<= all visited) encoded
            how = (f"{p.rounds} x {p.dagger_steps} DAgger steps at {rates['dagger_steps_per_s']:.1f}/s; features at "
                   f"{rates['feature_img_per_s']:.0f} img/s; head {p.head_epochs} epochs at {rates['head_frames_per_s']:.0f} frames/s")
        else:
            rate = ft_rate
            fit = sum((later if (r and later) else p.epochs) * f / rate for r, f in enumerate(frames))
            how = (f"{p.rounds} x {p.dagger_steps} DAgger steps at {rates['dagger_steps_per_s']:.1f}/s; {p.epochs} epochs "
                   f"over {frames[0]}..{frames[-1]} frames at {rate:.1f} frames/s"
                   + (" (bf16 autocast)" if key != "finetune_frames_per_s" and key in rates else ""))
        rows.append({"stage": f"dagger-<method>-{mode} (each of {n_runs})", "hours": (collect + fit) / 3600,
                     "per_method": True, "how": how})
        rows.append({"stage": f"eval-<method>-{mode} (each of {n_runs})",
                     "hours": (curve_steps / eval_rate + (p.rounds + 1) * build) / 3600, "per_method": True,
                     "how": f"curves: {curve_steps:.0f} env steps at {eval_rate:.1f} steps/s ({workers} workers) + "
                            f"{p.rounds + 1} x {build:.0f} s of town builds; episode lengths from the autopilot's rows"})
        if not every:
            rows.append({"stage": f"final-<method>-{mode}-rRR (each of {n_runs}, x2: best and last)",
                         "hours": (final_steps / eval_rate + build) / 3600, "per_method": True, "times": 2,
                         "how": f"{final_steps:.0f} env steps ({p.final_routes or 'all'} routes a split x {len(p.eval_seeds)} seeds) at {eval_rate:.1f} steps/s"})
        if p.bc_baseline:  # BC's loop runs f_E on every batch (no feature cache); round 0 only
            rate = rates["feature_img_per_s"] if mode == "frozen" else ft_rate
            n_bc = len(p.bc_baseline)
            rows.append({"stage": f"bc-<method>-{mode} + its curves and final (each of {n_bc})", "times": n_bc,
                         "hours": (p.bc_epochs * p.demo_frames / rate + curve_steps / (p.rounds + 1) / eval_rate
                                   + final_steps / eval_rate + 2 * build) / 3600,
                         "how": f"{p.bc_epochs} epochs over {p.demo_frames} frames at {rate:.0f} frames/s; one "
                                f"round's curves; one final"})
    if p.ceilings == "rerun":
        rows.append({"stage": "ceilings", "hours": 2 * final_steps / (rates["demo_steps_per_s"] * workers) / 3600,
                     "how": "autopilot + coach at coach-step speed"})
    total = sum(r["hours"] * (n_runs if r.get("per_method") else n_methods if r.get("per_encoder") else 1)
                * r.get("times", 1) for r in rows)
    seeds = f" x {len(p.train_seeds)} training seeds" if len(p.train_seeds) > 1 else ""
    rows.append({"stage": "total", "hours": total, "how": f"{n_methods} methods{seeds} x {len(p.modes)} mode{'s' if len(p.modes) > 1 else ''} ({', '.join(p.modes)})"})
    return rows


def rates_caveats(preset: StudyPreset, rates: Mapping[str, Any], *, threads: Optional[int] = None,
                  flags: Optional[Flags] = None) -> List[str]:
    """Where the rates were measured on another footing than a run here would have: other bf16 units (so another
    precision), another evaluation precision, other torch threads. Empty where they match or were not recorded."""
    out = []
    units = bf16_units(flags)
    if "bf16_units" in rates and list(rates["bf16_units"]) != units:
        out.append(f"the rates were measured on a CPU with bf16 units {rates['bf16_units']} and this one has {units}: "
                   "measure them here (--measure-rates)")
    here = resolve_precision(preset.eval_precision, device=preset.device, flags=flags)
    if rates.get("eval_precision", here) != here:
        out.append(f"evaluation was timed in {rates['eval_precision']} and runs in {here} here")
    if threads is not None and rates.get("threads", threads) != threads:
        out.append(f"the rates were measured with {rates['threads']} torch threads and the run would use {threads}")
    return out


def dry_run(preset: StudyPreset, *, rates_path: Path, n_methods: Optional[int] = None, threads: Optional[int] = None,
            log=print) -> List[Dict[str, Any]]:
    if not rates_path.is_file():
        raise FileNotFoundError(f"no measured rates at {rates_path} (preset {preset.name}, device {preset.device}): "
                                "run the same command with --measure-rates instead of --dry-run first")
    rates = json.loads(rates_path.read_text())
    if rates.get("device", "cpu") != preset.device:
        raise ValueError(f"{rates_path} was measured on {rates.get('device', 'cpu')!r} and preset {preset.name} runs "
                         f"on {preset.device!r}: measure its rates on that device (--measure-rates)")
    rows = estimate(preset, rates, n_methods=n_methods)
    log(f"study {preset.name}: estimated from {rates_path} (measured {rates.get('date')}, load average "
        f"{rates.get('load_average')})")
    for c in rates_caveats(preset, rates, threads=threads):
        log(f"  note: {c}")
    for r in rows:
        flag = "  <-- over 2.5 h" if r["hours"] > 2.5 and r["stage"] != "total" else ""
        log(f"  {r['stage']:<40} {r['hours']:7.2f} h   {r['how']}{flag}")
    return rows
