"""Coach demonstrations with the camera: env steps/s of one episode at a time (``collect`` with n_envs=1:
``DaggerTrainer``'s default, as the study's demos stage runs it) against lockstep episodes in one process
(agents/cilrs/collect.py) and over two processes, in the same run, on the same jobs (routes, reset seeds and
episode lengths), frames stored at 64 x 114.

    python -m benchmarks.collect_speed --episodes 16 --steps 600
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from benchmarks.results_io import write_results


def _quiet(line: str) -> None:  # module-level: the two-process arm pickles its log function
    pass


def _start_only(make) -> None:  # what a spawned collection worker does before its first step
    parts = make()
    parts["env_fn"]().reset(seed=0)


def worker_start_s(make) -> float:
    """Seconds a spawned worker takes to import, load the coach and build its first env (paid once per
    collection, so a long collection, such as the recipe's 208k demonstration steps, hardly sees it)."""
    import multiprocessing as mp

    t0 = time.perf_counter()
    p = mp.get_context("spawn").Process(target=_start_only, args=(make,))
    p.start()
    p.join()
    return time.perf_counter() - t0


def run(episodes: int, steps: int, n_envs: int) -> dict:
    import carlalite_env
    from agents.cilrs.collect import collect, collect_parallel, plan_jobs
    from agents.cilrs.model import image_size_for
    from benchmarks.cilrs_recipe import _Make

    routes = carlalite_env.list_routes("train")
    size = image_size_for(64)
    jobs = plan_jobs(routes, episodes, seed=0, round_index=0, max_steps=steps)
    noise = {"start_prob": 0.02, "burst_steps": 10, "steer_peak": (0.1, 0.3), "seed": 0}
    tmp = Path(tempfile.mkdtemp(prefix="collect_speed_"))
    rows = []
    try:
        make = _Make(carlalite_env.DEFAULT_CONFIG["traffic"], noise)
        parts = make()
        parts["env_fn"]().close()  # numba's first compile is not part of any arm

        for label, fn, procs, at_once in (  # one at a time: one env, the coach at batch 1, the same jobs
                ("one episode at a time (n_envs=1, DaggerTrainer's default)", lambda: collect(
                    jobs, data_dir=tmp / "one", round_index=0, n_envs=1, store_size=size, log=_quiet, **parts), 1, 1),
                (f"lockstep, {n_envs} episodes in one process", lambda: collect(jobs, data_dir=tmp / "lock",
                 round_index=0, n_envs=n_envs, store_size=size, log=_quiet, **make()), 1, n_envs),
                (f"lockstep, {n_envs} episodes in each of 2 processes", lambda: collect_parallel(
                    jobs, make=make, workers=2, data_dir=tmp / "par", round_index=0, n_envs=n_envs, store_size=size,
                    log=_quiet), 2, 2 * n_envs)):
            t0 = time.perf_counter()
            metas = fn()
            rows.append({"arm": label, "processes": procs, "episodes_at_once": at_once,
                         "steps": sum(m["visited_steps"] for m in metas),
                         "seconds": round(time.perf_counter() - t0, 1)})
        start = worker_start_s(make)  # the spawned arm pays it inside its seconds; the others before t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    base = rows[0]["steps"] / rows[0]["seconds"]
    for r in rows:
        r["steps_per_s"] = round(r["steps"] / r["seconds"], 1)
        r["speedup"] = round(r["steps_per_s"] / base, 2)
        r["worker_start_s"] = round(start, 1) if r["processes"] > 1 else 0.0
        r["steps_per_s_after_start"] = round(r["steps"] / (r["seconds"] - r["worker_start_s"]), 1)
        r["speedup_after_start"] = round(r["steps_per_s_after_start"] / base, 2)
    return {"episodes": episodes, "steps_per_episode": steps, "rows": rows}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.collect_speed", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--steps", type=int, default=600, help="steps per episode (a cap; whole routes are longer)")
    ap.add_argument("--n-envs", type=int, default=8, help="lockstep episodes per process")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    res = run(args.episodes, args.steps, args.n_envs)
    lines = [f"# Coach demonstrations with the camera: steps/s, {args.episodes} episodes x {args.steps} steps, busy "
             "traffic, frames stored at 64 x 114", "",
             "| arm | processes | episodes at once | steps | seconds | steps/s | x one at a time | worker start s | "
             "steps/s after the start | x one at a time after the start |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['arm']} | {r['processes']} | {r['episodes_at_once']} | {r['steps']} | {r['seconds']} | "
                     f"{r['steps_per_s']} | {r['speedup']} | {r['worker_start_s']} | {r['steps_per_s_after_start']} | "
                     f"{r['speedup_after_start']} |")
    md = "\n".join(lines)
    write_results("collect_speed", res, md, res["rows"])
    print(md)


if __name__ == "__main__":
    main()
