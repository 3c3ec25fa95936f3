"""Draw a coach run's learning curve (OUT/curve.csv of agents/coach/train.py --eval-every) as a PNG.

    python tools/coach_curve.py runs/coach_ft/curve.csv --out docs/coach_ppo_curve.png

Top: success %, driving score and route completion on the run's eval routes; bottom: the mean of each reward term a
step over the rollout before each point (agents/coach/curve.py). The trainer redraws OUT/curve.png at every point;
this draws one from any curve.csv, e.g. after copying a run's.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from agents.coach.curve import plot_curve, read_curve
from carlalite_env.cli import REQUIRED, option, parse_config


@dataclass
class CurveOptions:
    csv: str = option(REQUIRED, "a run's curve.csv", positional=True)
    out: str = option("", "the PNG to write (default: curve.csv's folder, curve.png)")
    title: str = option("", "figure title (default: the CSV's path)")


def main(argv=None) -> Path:
    opts = parse_config(CurveOptions, prog="python tools/coach_curve.py", description=__doc__, argv=argv)
    rows = read_curve(opts.csv)
    if not rows:
        raise SystemExit(f"{opts.csv} holds no learning-curve rows (is it OUT/curve.csv of a run with --eval-every?)")
    png = plot_curve(rows, opts.out or Path(opts.csv).with_name("curve.png"), title=opts.title or opts.csv)
    print(f"wrote {png} ({len(rows)} points, {int(rows[0]['num_timesteps'])}-{int(rows[-1]['num_timesteps'])} "
          "env steps)")
    return png


if __name__ == "__main__":
    main()
