"""Road-layout augmentations of BEV batches (fit's ``--layout-mirror`` and ``--layout-mix``; PPO's cloning
steps in ``agents/coach/train.py`` take the same ones).

The cloned coach keys on a junction's outline and stands still at junction kinds the train towns lack
(``tools/coach_stops.py``). Both overlays add road where a frame's label does not depend on it: the label (the
autopilot's) reads the route, agents and stop lines, which stay as they are. The shipped coach trains with both
at 0.25 (fits 6-9; ``agents/coach/checkpoints/README.md``).
"""
from __future__ import annotations

import numpy as np

from carlalite_env.config import DEFAULT_CONFIG
from carlalite_env.sensors import bev as bev_channels

LAYOUT = [bev_channels.ROAD, bev_channels.MARKINGS]  # the static layout channels (0, 2) the overlays touch
LANE_PX = 3.5 * DEFAULT_CONFIG["bev"]["pixels_per_m"]  # [px] a lane of every town (3.5 m) in the default BEV


def mirror_layout(bev: np.ndarray, share: float, rng: np.random.Generator, lane_px: float = LANE_PX) -> np.ndarray:
    """Copy of a (B, C, S, S) BEV batch in which a random `share` of the frames has its static layout (road,
    lane markings: channels 0 and 2) overlaid with its own mirror image about the centre line of a one-lane-each-
    way road (half a lane left of the ego, who is centred in column S/2): a T-junction's bar gains its missing
    arm, a road a phantom lane beside it.

    Why: at the test towns' junction kinds that no train town has (Town02's one-lane 4-way crossing S) the
    cloned coach stands at a green light (tools/coach_stops.py), and the same overlay on a Town01 T-junction
    turns its drive-off (+0.3 to +0.7) into a brake (0.0 to -1.0). No agent is on a phantom arm."""
    out = bev.copy()
    S = bev.shape[2]
    axis = S / 2 - lane_px / 2  # continuous pixel coordinate; pixel j's centre is j + 0.5
    cols = np.clip(np.round(2 * axis - np.arange(S) - 1).astype(np.int64), 0, S - 1)
    sel = np.flatnonzero(rng.random(len(bev)) < share)
    layout = bev[np.ix_(sel, LAYOUT)]
    out[np.ix_(sel, LAYOUT)] = np.maximum(layout, layout[..., cols])
    return out


def mix_layout(bev: np.ndarray, share: float, rng: np.random.Generator) -> np.ndarray:
    """Copy of a (B, C, S, S) BEV batch in which a random `share` of the frames gains, off its own road, the road
    and lane markings (channels 0 and 2) of another frame of the batch (a random one, flipped left-right half
    of the time): phantom roads, junction arms and links of other places, where the frame has no road.

    Why: the mirror overlay (`mirror_layout`) taught the coach to cross S, a junction kind the train towns lack;
    the test towns have more (Town05's X1, a wide curved link onto the expressway, holds the coach 24 m short of
    it with nothing but the road in view: tools/coach_stops.py). The frame's own road and markings stay."""
    out = bev.copy()
    sel = np.flatnonzero(rng.random(len(bev)) < share)
    if len(bev) < 2 or not len(sel):
        return out
    other = (sel + rng.integers(1, len(bev), len(sel))) % len(bev)  # never the frame itself
    layout = bev[np.ix_(other, LAYOUT)]
    flip = rng.random(len(sel)) < 0.5
    layout[flip] = layout[flip][..., ::-1]
    off_road = bev[sel, bev_channels.ROAD] == 0  # (n, S, S): where the frame itself has no road
    for k, c in enumerate(LAYOUT):
        out[sel, c] = np.where(off_road, np.maximum(bev[sel, c], layout[:, k]), bev[sel, c])
    return out


def augment_layout(bev: np.ndarray, rng_for, *, mirror: float = 0.0, mix: float = 0.0) -> np.ndarray:
    """The layout augmentations that are on, in their fixed order (mirror, then mix), for fit and for PPO's
    cloning steps alike. rng_for(tag) gives each one's generator (tags 11, 13): fit seeds them per batch, so a
    resumed fit replays them."""
    if mirror:
        bev = mirror_layout(bev, mirror, rng_for(11))
    if mix:
        bev = mix_layout(bev, mix, rng_for(13))
    return bev
