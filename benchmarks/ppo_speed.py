"""PPO throughput of examples/train_coach.py on LeaderboardLite-v0's train split: env steps/s of collection, of the
update and overall, for today's settings and the throughput levers, in one run (docs/coach.md explains them).

    python -m benchmarks.ppo_speed                   # 2 PPO iterations an arm (a few minutes); results/ppo_speed.*
    python -m benchmarks.ppo_speed --updates 6       # steadier rates
    python -m benchmarks.ppo_speed --arms today,fast --no-kernels

Two tables:
- kernels: one PPO gradient step of the coach policy (forward, loss, backward, Adam) per sample, at the arms'
  minibatch size, for each precision, memory layout and CNN (Roach's XtMaCNN and a stack sized for the 96 px
  BEV); bf16 only where ``precision="auto"`` picks it (a CPU without bf16 units emulates it);
- PPO arms: ``agents.coach.train.train`` itself on the real env, ``--updates`` iterations each; the rates count
  the iterations after the first (town builds and kernel set-up), and every update runs all its epochs
  (target_kl off), so arms compare at equal work.
The process runs torch on one thread (the trainer's default); the CPU model, its bf16 flags and the load
average go into the result file, since other processes on the machine share the cores.
"""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import dataclass, replace

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
for _k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_k, "1")

import numpy as np
import torch as th

from agents.coach.precision import set_compute
from agents.coach.train import CoachTrainOptions, PhaseTimes, train
from agents.hardware import bf16_units, resolve_precision
from benchmarks.results_io import RESULTS, cpu_model, write_results
from carlalite_env.cli import option, parse_config

# A conv stack sized for the 96 px BEV: a stride-4 stem (96 -> 24) and three stride-2 convs to 3 x 3, against
# XtMaCNN's six convs whose last two run at 3 px.
CNN_96PX = ((32, 4, 4), (64, 3, 2), (128, 3, 2), (256, 3, 2))
CNNS = {"XtMaCNN": None, "96px stem": CNN_96PX}

TODAY = dict(vec_env="subproc", n_envs=2, workers=0, n_steps=1024, batch_size=256, n_epochs=10, precision="fp32",
             channels_last=False)
# name -> (what changes against today, CoachTrainOptions fields)
ARMS = {
    "today": ("examples/train_coach.py's defaults before the levers", TODAY),
    "today+compute": ("precision auto, channels-last", dict(TODAY, precision="auto", channels_last=True)),
    "lockstep16": ("+ 16 envs in lockstep in the training process, 128 steps each (same 2048-step rollout)",
                   dict(TODAY, vec_env="lockstep", n_envs=16, n_steps=128, precision="auto", channels_last=True)),
    "lockstep16x2": ("+ the 16 envs over 2 worker processes",
                     dict(TODAY, vec_env="lockstep", n_envs=16, workers=2, n_steps=128, precision="auto",
                          channels_last=True)),
    "fast": ("lockstep16 + 4 epochs of 512-sample minibatches",
             dict(TODAY, vec_env="lockstep", n_envs=16, n_steps=128, n_epochs=4, batch_size=512, precision="auto",
                  channels_last=True)),
    "subproc16": ("today+compute on 16 SubprocVecEnv envs, 128 steps each: lockstep16's processes of SB3",
                  dict(TODAY, n_envs=16, n_steps=128, precision="auto", channels_last=True)),
}
DEFAULT_ARMS = ("today", "today+compute", "lockstep16", "fast")


@dataclass(frozen=True, kw_only=True)
class PPOSpeedOptions:
    """Options of python -m benchmarks.ppo_speed."""

    arms: str = option(",".join(DEFAULT_ARMS), f"comma-separated PPO arms, of {list(ARMS)}")
    updates: int = option(2, "PPO iterations (collect + update) an arm; the first is warm-up, so >= 2")
    kernels: bool = option(True, "also time one gradient step per precision x layout x CNN")
    kernel_repeats: int = option(3, "gradient steps timed per kernel row (median)")
    seed: int = option(0, "seeds PPO and the envs")
    out: str = option("ppo_speed", "result name under results/ (.json, .csv, .md, .png)")

    def __post_init__(self):
        unknown = [a for a in self.arm_names() if a not in ARMS]
        if unknown or not self.arm_names():
            raise ValueError(f"unknown arms {unknown or self.arms!r}; valid: {list(ARMS)}")
        if self.updates < 2:
            raise ValueError(f"updates must be >= 2 (the first iteration is warm-up), got {self.updates}")
        if self.kernel_repeats < 1:
            raise ValueError(f"kernel_repeats must be >= 1, got {self.kernel_repeats}")

    def arm_names(self):
        return [a for a in self.arms.split(",") if a]


def _train_space():
    import gymnasium as gym

    import carlalite_env  # noqa: F401  (registers the ids)
    from agents.coach.train import TRAIN_ENV_KWARGS

    env = gym.make("LeaderboardLite-v0", **TRAIN_ENV_KWARGS)
    spaces = env.observation_space, env.action_space
    env.close()
    return spaces


def _random_batch(obs_space, n: int, rng: np.random.Generator) -> dict:
    bev = rng.integers(0, 256, (n, *obs_space["bev"].shape), dtype=np.uint8)
    return {"bev": th.as_tensor(bev).float() / 255,  # as SB3's preprocess_obs hands it to the policy
            "measurements": th.as_tensor(rng.normal(size=(n, obs_space["measurements"].shape[0])), dtype=th.float32),
            "speed": th.ones(n, 1), "command": th.nn.functional.one_hot(th.zeros(n, dtype=th.long), 6).float()}


def _ms_per_sample(policy, obs: dict, actions: th.Tensor, repeats: int) -> float:
    """Median CPU ms per sample of one PPO-shaped gradient step (evaluate_actions, loss, backward, Adam)."""
    def step():
        values, log_prob, entropy = policy.evaluate_actions(obs, actions)
        loss = -log_prob.mean() + 0.5 * values.pow(2).mean() - 0.01 * entropy.mean()
        policy.optimizer.zero_grad()
        loss.backward()
        policy.optimizer.step()

    step()  # kernel set-up
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        step()
        times.append(time.process_time() - t0)
    return 1000 * float(np.median(times)) / len(actions)


def kernel_rows(batch_size: int, repeats: int, seed: int, sweep_batches=(128, 256, 512)) -> list[dict]:
    """CPU ms per sample of a gradient step of CoachPolicy (one thread) on random observations: every CNN x
    precision x layout at ``batch_size``, then the minibatch sizes ``sweep_batches`` in the fastest setting."""
    from agents.coach.policy import CoachPolicy

    obs_space, action_space = _train_space()
    rng = np.random.default_rng(seed)
    precisions = ["fp32"] + (["bf16"] if resolve_precision("auto") == "bf16" else [])
    batches = {n: (_random_batch(obs_space, n, rng), th.as_tensor(rng.uniform(-0.9, 0.9, (n, 2)), dtype=th.float32))
               for n in sorted({batch_size, *sweep_batches})}
    rows, policies = [], {}
    for cnn, convs in CNNS.items():
        th.manual_seed(seed)
        kwargs = {} if convs is None else dict(features_extractor_kwargs=dict(convs=convs))
        policies[cnn] = CoachPolicy(obs_space, action_space, lambda _: 1e-4, **kwargs)
        for precision in precisions:
            for channels_last in (False, True):
                set_compute(policies[cnn], precision=precision, channels_last=channels_last)
                ms = _ms_per_sample(policies[cnn], *batches[batch_size], repeats)
                rows.append({"cnn": cnn, "precision": precision, "channels_last": channels_last,
                             "batch_size": batch_size, "ms_per_sample": round(ms, 3)})
                print(rows[-1], flush=True)
    best = min((r for r in rows if r["cnn"] == "XtMaCNN"), key=lambda r: r["ms_per_sample"])
    set_compute(policies["XtMaCNN"], precision=best["precision"], channels_last=best["channels_last"])
    for n in sweep_batches:
        if n != batch_size:
            ms = _ms_per_sample(policies["XtMaCNN"], *batches[n], repeats)
            rows.append(dict(best, batch_size=n, ms_per_sample=round(ms, 3)))
            print(rows[-1], flush=True)
    base = next(r["ms_per_sample"] for r in rows if r["cnn"] == "XtMaCNN" and r["precision"] == "fp32"
                and not r["channels_last"])
    for r in rows:
        r["x_fp32_contiguous"] = round(base / r["ms_per_sample"], 2)
    return rows


def tree_cpu_seconds() -> float:
    """CPU seconds of this process and its live descendants (env workers), read from Linux's /proc; this process
    alone elsewhere."""
    own = time.process_time()
    try:
        tick, me, table = os.sysconf("SC_CLK_TCK"), os.getpid(), {}
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    with open(f"/proc/{entry}/stat") as f:
                        fields = f.read().rsplit(")", 1)[1].split()  # the name may hold spaces
                except OSError:  # the process ended meanwhile
                    continue
                table[int(entry)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / tick)  # ppid, utime+stime
    except (OSError, ValueError, AttributeError):
        return own
    children: dict = {}
    for pid, (ppid, _) in table.items():
        children.setdefault(ppid, []).append(pid)
    total, todo = own, list(children.get(me, []))
    while todo:
        pid = todo.pop()
        total += table[pid][1]
        todo += children.get(pid, [])
    return total


def run_arm(name: str, updates: int, seed: int) -> dict:
    fields = ARMS[name][1]
    rollout = fields["n_envs"] * fields["n_steps"]
    tmp = tempfile.mkdtemp(prefix=f"ppo_speed_{name}_")
    options = replace(CoachTrainOptions(), **fields, total_steps=updates * rollout, out=tmp, seed=seed,
                      target_kl=0.0, checkpoint_every=10 * updates * rollout, keep_checkpoints=1, progress=False)
    phases = PhaseTimes(cpu_clock=tree_cpu_seconds)
    load0, t0 = os.getloadavg()[0], time.perf_counter()
    try:
        model = train(options, callbacks=[phases])
        precision = resolve_precision(options.precision, device=options.device)
        del model
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    wall = time.perf_counter() - t0
    rates, first = phases.rates(skip=1), phases.rates()
    row = {"arm": name, "vec_env": fields["vec_env"], "n_envs": fields["n_envs"], "workers": fields["workers"],
           "n_steps": fields["n_steps"], "n_epochs": fields["n_epochs"], "batch_size": fields["batch_size"],
           "precision": precision, "channels_last": fields["channels_last"],
           **{f"{phase}_steps_per_{clock}": round(rates[f"{phase}_steps_per_{clock}"], 1)
              for clock in ("s", "cpu_s") for phase in ("collect", "update", "overall")},
           "measured_env_steps": rates["env_steps"],
           "epochs_run": int(np.mean([r["epochs"] for r in phases.rows[1:]])),
           "approx_kl": float(np.mean([r["approx_kl"] for r in phases.rows[1:]])),
           "overall_steps_per_s_with_warmup": round(first["overall_steps_per_s"], 1),
           "wall_s": round(wall, 1), "load_average_start": round(load0, 2), "load_average_end": round(os.getloadavg()[0], 2)}
    print(row, flush=True)
    return row


def _plot(rows: list[dict], path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["arm"] for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(1.6 * len(rows) + 2, 3.6))
    for k, (key, label) in enumerate((("collect_steps_per_cpu_s", "collection"), ("update_steps_per_cpu_s", "update"),
                                      ("overall_steps_per_cpu_s", "overall"))):
        ax.bar(x + (k - 1) * 0.27, [r[key] for r in rows], 0.27, label=label)
    ax.set_xticks(x, names)
    ax.set_yscale("log")
    ax.set_ylabel("env steps per CPU-second")
    ax.set_title("PPO throughput of examples/train_coach.py, same run (results/ppo_speed.md)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    args = parse_config(PPOSpeedOptions, prog="python -m benchmarks.ppo_speed", description=__doc__, argv=argv)
    th.set_num_threads(1)
    res = {"bf16_cpu_flags": bf16_units(), "auto_precision": resolve_precision("auto"),
           "torch": th.__version__, "torch_threads": th.get_num_threads(), "load_average_start": os.getloadavg(),
           "updates_per_arm": args.updates}
    batch = max(ARMS[a][1]["batch_size"] for a in args.arm_names())
    res["kernels"] = kernel_rows(batch, args.kernel_repeats, args.seed) if args.kernels else []
    rows = [run_arm(name, args.updates, args.seed) for name in args.arm_names()]
    base = next((r["overall_steps_per_s"] for r in rows if r["arm"] == "today"), None)
    base_cpu = next((r["overall_steps_per_cpu_s"] for r in rows if r["arm"] == "today"), None)
    for r in rows:
        r["x_today_overall"] = round(r["overall_steps_per_s"] / base, 2) if base else float("nan")
        r["x_today_overall_cpu"] = round(r["overall_steps_per_cpu_s"] / base_cpu, 2) if base_cpu else float("nan")
    res["arms"], res["load_average_end"] = rows, os.getloadavg()
    res["arm_notes"] = {a: ARMS[a][0] for a in args.arm_names()}

    lines = ["# PPO throughput of examples/train_coach.py (LeaderboardLite-v0 train split, busy traffic)", "",
             f"CPU: {cpu_model()}, {os.cpu_count()} cores; bf16 flags: {', '.join(res['bf16_cpu_flags']) or 'none'} "
             f"(precision='auto' -> {res['auto_precision']}); torch {th.__version__}, 1 thread; load average "
             f"{res['load_average_start'][0]:.2f} at start, {res['load_average_end'][0]:.2f} at end.", "",
             f"## PPO arms ({args.updates} iterations each; rates over iterations 2-{args.updates}, every epoch run)", "",
             "Env steps per CPU-second count the work (CPU seconds of the trainer and its env processes: robust to "
             "other load); per wall-second, what the machine gave under its load. On idle cores the two agree for "
             "one-process arms; arms with env processes can beat their CPU rate on the wall clock.", "",
             "| arm | vec env (envs, workers) | steps/env | epochs | batch | precision | channels-last | collection "
             "/ CPU-s | update / CPU-s | **overall / CPU-s** | x today | collection / s | update / s | **overall / s** "
             "| x today | approx_kl | load start / end |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['arm']} | {r['vec_env']} ({r['n_envs']}, {r['workers']}) | {r['n_steps']} | {r['epochs_run']} | "
              f"{r['batch_size']} | {r['precision']} | {'yes' if r['channels_last'] else 'no'} | "
              f"{r['collect_steps_per_cpu_s']} | {r['update_steps_per_cpu_s']} | **{r['overall_steps_per_cpu_s']}** | "
              f"{r['x_today_overall_cpu']} | {r['collect_steps_per_s']} | {r['update_steps_per_s']} | "
              f"**{r['overall_steps_per_s']}** | {r['x_today_overall']} | {r['approx_kl']:.4f} | "
              f"{r['load_average_start']} / {r['load_average_end']} |" for r in rows]
    lines += [""] + [f"- {a}: {note}" for a, note in res["arm_notes"].items()]
    if res["kernels"]:
        lines += ["", f"## One PPO gradient step of the coach policy, CPU ms per sample (median of "
                      f"{args.kernel_repeats}): every CNN x precision x layout at minibatch {batch}, then other "
                      "minibatches in the fastest XtMaCNN setting", "",
                  "| CNN | precision | channels-last | minibatch | CPU ms/sample | x fp32 contiguous XtMaCNN |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {k['cnn']} | {k['precision']} | {'yes' if k['channels_last'] else 'no'} | {k['batch_size']} | "
                  f"{k['ms_per_sample']} | {k['x_fp32_contiguous']} |" for k in res["kernels"]]
        lines += ["", f"- 96px stem: conv rows (out_channels, kernel, stride) {list(CNN_96PX)}"]
    md = "\n".join(lines)
    write_results(args.out, res, md, rows)
    _plot(rows, RESULTS / f"{args.out}.png")
    print(md)


if __name__ == "__main__":
    main()
