"""Is the test split's gap the towns or the weathers? Score an agent on one split's routes under ANOTHER split's
weathers (test routes under the eval weathers, or the train routes under the test weathers).

A diagnostic only: the benchmark never does this (the env refuses a weather outside its split, the leakage rule of
docs/routes.md), so this tool widens the split's weather list in its own process (``--workers 0``: no spawned
worker would see the change) and writes its table under a name that says so.

    python tools/cilrs_weather_swap.py --agent agents/cilrs/checkpoints/recipe_spatial_r0.pt --standstill-rule \
        --split test --weathers-of eval --seeds 0 --out runs/weather_swap
"""
from __future__ import annotations

import argparse


def main(argv=None):
    from carlalite_env.sensors import weather as W

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", required=True, help="a CILRS agent or head file")
    ap.add_argument("--standstill-rule", action="store_true", help="the agent acts with CIL's standstill rule")
    ap.add_argument("--split", required=True, choices=["eval", "test"], help="whose routes are driven")
    ap.add_argument("--weathers-of", required=True, choices=sorted(W.SPLIT_WEATHERS), help="whose weathers")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--routes", type=int, default=None, help="N routes (None: all of the split)")
    ap.add_argument("--out", default="runs/weather_swap")
    args = ap.parse_args(argv)

    from agents.cilrs.rules import with_standstill_rule
    from benchmarks.leaderboard import LeaderboardOptions, run_leaderboard

    from benchmarks import leaderboard

    W.SPLIT_WEATHERS[args.split] = W.SPLIT_WEATHERS[args.weathers_of]  # this process only (see above)
    leaderboard.SPLIT_WEATHER_NOTE[args.split] = f"{args.split} routes, {args.weathers_of} weathers: a diagnostic"
    agent = str(with_standstill_rule(args.agent, out_dir=args.out)) if args.standstill_rule else args.agent
    opts = LeaderboardOptions(agent=f"cilrs:{agent}", splits=(args.split,), seeds=tuple(args.seeds), routes=args.routes,
                              workers=0, episodes_per_worker=32, out=args.out,
                              name=f"weather_swap_{args.split}_routes_{args.weathers_of}_weathers")
    run_leaderboard(opts)


if __name__ == "__main__":
    main()
