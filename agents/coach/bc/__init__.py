"""Behaviour cloning of the coach from the privileged autopilot (DART-style demonstrations), and DAgger rounds.

A departure from Roach, which is RL-only (10M PPO steps, ~3.4 GPU-days): on a 2-core CPU, plain PPO
from scratch runs at ~30-40 env steps/s, i.e. ~100-150k steps/hour, far too few to learn to drive. So the
coach is cloned from ``agents/autopilot.py`` (the rule-based privileged expert) and improved by DAgger rounds
in which the coach drives and the autopilot labels. The shipped ``agents/coach/checkpoints/coach.zip`` is such
a clone and holds no PPO update: PPO fine-tunes of clones (``agents/coach/train.py --init-from``) lowered the
driving score or brought back waiting (``docs/findings.md``; the recipe: ``agents/coach/checkpoints/README.md``).

    python -m agents.coach.bc collect --out runs/coach_bc        # demos on the TRAIN split, 2 workers
    python -m agents.coach.bc fit --out runs/coach_bc            # -> runs/coach_bc/bc_coach.zip + bc_log.csv
    # DAgger round: the coach drives, the autopilot labels; then continue the fit on all shards
    python -m agents.coach.bc collect --out runs/coach_bc --seed 9000 --driver runs/coach_bc/bc_coach.zip
    python -m agents.coach.bc fit --out runs/coach_bc --init-from runs/coach_bc/bc_coach.zip

By job: ``collection`` (demonstrations, one shard per episode in ``OUT/data/``; format and reader:
``agents/coach/demos.py``), ``augment`` (the road-layout overlays), ``losses`` (Beta NLL + mode MSE, the
critic on detached features), ``fitting`` (the resumable loop), ``hazards`` (the frames the brake-recall probe
scores), ``cli``.

Demonstrations (DART, Laskey et al. 2017): the env executes the autopilot's action plus Gaussian noise, the
label is the clean autopilot action at the visited state, so the data holds the expert's recoveries from the
small drifts the noise causes. Fit: the policy's actor maximises the Beta log-likelihood of the label plus
``mode_coef`` x MSE between the Beta mode (the deterministic action) and the label; the value head is regressed
on the discounted returns from detached features.

``fit``'s options are the ones the shipped coach's nine fits were run with
(``agents/coach/checkpoints/coach_provenance.json``). Loss weights of drive-off and hazard frames and a shift of
the road layout, tried and left out of every shipped fit (``docs/findings.md``), are not options.
"""
from agents.coach.bc.augment import LANE_PX, augment_layout, mirror_layout, mix_layout
from agents.coach.bc.cli import main
from agents.coach.bc.collection import DEMO_ENV_KWARGS, CollectOptions, collect, discounted_returns
from agents.coach.bc.fitting import FitOptions, evaluate, fit, new_bc_policy
from agents.coach.bc.hazards import HAZARD_AHEAD_M, hazard_frames
from agents.coach.bc.losses import LABEL_CLIP, bc_losses

__all__ = ["CollectOptions", "collect", "discounted_returns", "DEMO_ENV_KWARGS", "FitOptions", "fit", "evaluate",
           "new_bc_policy", "bc_losses", "LABEL_CLIP", "augment_layout", "mirror_layout", "mix_layout", "LANE_PX",
           "hazard_frames", "HAZARD_AHEAD_M", "main"]
