"""The study's settings: one frozen ``StudyPreset`` per scale (smoke | lite | lite-frozen | lite-drive | full), and the paper's numbers.

    smoke        every stage on its real code path at tiny sizes (a test runs it end to end on 2 CPU cores)
    lite         a table worth reading from a 2-core CPU machine: resnet18 at 64 px, 4 methods fine-tuned (the
                 paper's protocol), 2 DAgger rounds; final and best rounds on all 76 routes x 3 seeds, per-round
                 curves on 4 town-stratified routes of each split, seed 0; estimate with ``--dry-run``
    lite-frozen  the same with f_E frozen (the representation probe), in lite's run folder
    lite-drive   lite on the CILRS recipe that drives (docs/cilrs.md): frozen f_E with a spatial head, 208k frames of
                 whole routes, one fine-tuned DAgger round, 2 training seeds; finals on 12 + 12 routes x 3 seeds
    full   the paper's scale for one GPU: resnet50 at 128 px (shorter side), 20 epochs (x0.1 from 15), batch
           256, 5 DAgger rounds, every round on every route x 3 seeds; CUDA in mixed precision

The paper (Juneja et al., Tables 3 and 4: best over DAgger rounds, mean +- std over 3 seeds) is quoted in
``PAPER_TABLES`` for the report's side-by-side columns.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional, Tuple

from agents.hardware import check_precision
from carlalite_env import DEFAULT_CONFIG, TRAFFIC
from carlalite_env.cli import replace_checked

REPO_ROOT = Path(__file__).resolve().parents[1]
METHODS = ("random", "supervised", "dino", "vpr")  # the study's rows (agents.encoders.ENCODER_METHODS)
EXTRA_METHODS = ("imagenet", "supervised_scene", "dino_supinit")  # added when their weights file exists
MODES = ("frozen", "finetune")
EVAL_SPLITS = ("eval", "test")  # the splits every agent is scored on: train routes under eval weathers, test

# Paper Tables 3 ("route completion" = success %) and 4 ("distance completion" = RC %), train town & weather /
# new town & weather; "Baseline" is ImageNet-supervised; VPRPre is the authors' earlier work, same protocol.
PAPER_TABLES = {
    "success": {"ImageNet baseline": ((77.33, 4), (53.20, 1)), "VPRPre": ((81.33, 4), (60.25, 2)),
                "DINO": ((72.67, 3), (62.18, 7))},
    "route_completion": {"ImageNet baseline": ((89.36, 2), (72.23, 6)), "VPRPre": ((91.97, 3), (86.01, 0)),
                         "DINO": ((86.04, 1), (82.67, 6))},
}
PAPER_ROW_OF = {"imagenet": "ImageNet baseline", "supervised": "ImageNet baseline", "vpr": "VPRPre", "dino": "DINO"}


@dataclass(frozen=True)
class StudyPreset:
    """Every knob of the study. Sizes in frames/steps at 10 Hz; image sizes are the camera's shorter side [px]."""

    name: str = "custom"
    home: str = ""  # the preset whose run folder, archive and measured rates this one shares (empty: its own name)
    # a. encoders
    methods: Tuple[str, ...] = METHODS  # rows of the tables
    extra_methods: Tuple[str, ...] = EXTRA_METHODS  # rows added when their weights exist (imagenet: torchvision's file)
    arch: str = "resnet18"  # f_E (paper: resnet50)
    image_size: int = 64  # [px] shorter side the camera is resized to (frames are stored at this size too)
    # b. demonstrations (shared by every method)
    demo_frames: int = 20_000  # coach-driven frames, all kept
    train_routes: Optional[Tuple[str, ...]] = None  # route ids to drive (None: every train route)
    collect_max_episode_steps: Optional[int] = 600  # cap per collection episode (spreads data over routes)
    noise_start_prob: float = 0.02  # recovery noise: P(a burst starts) per step (agents/cilrs/recovery.py)
    noise_burst_steps: int = 10  # [steps] burst length
    noise_steer_peak: Tuple[float, float] = (0.1, 0.3)  # peak |steer offset| of a burst
    demo_cover: bool = False  # drive the train routes in turn, each whole (collect_max_episode_steps then caps the
    # DAgger rounds only); False: random routes, capped (docs/cilrs.md, the recipe's demonstrations)
    collect_envs: int = 1  # collection episodes stepped in lockstep in one process (one batched coach/agent forward)
    coach: str = "agents/coach/checkpoints/coach.zip"  # the coach file that drives and labels (relative: to the
    # repository root); the default is the cloned coach every committed study result was labelled by
    # c. DAgger
    modes: Tuple[str, ...] = MODES  # frozen (f_E fixed, features cached) | finetune (the paper)
    rounds: int = 3  # DAgger rounds after round 0 (agents 0..rounds; paper: 5)
    dagger_steps: int = 10_000  # agent-driven steps per round r >= 1
    frame_cap_fraction: float = 0.2  # a round's kept frames that train: at most this x demo_frames (Roach ~20 %)
    train_seeds: Tuple[int, ...] = (0,)  # training runs per method and mode (init, minibatches, DAgger episodes);
    # the demonstrations are shared (seed); a seed other than ``seed`` names its stages "-s<seed>"
    pool: str = "avg"  # f_E's map to f_M: avg (the paper) | spatial (a head on the un-pooled map; docs/cilrs.md)
    standstill_rule: bool = False  # CIL's standstill rule when the agents act (DAgger rounds and evaluation)
    overspeed_margin: Optional[float] = None  # [m/s] the overspeed rule (CILRSConfig.overspeed_margin) when the
    # agents are scored (curves, finals); the DAgger rounds drive without it, as the measured recipe did
    restart_after_s: Optional[float] = None  # [s] the restart rule (CILRSConfig.restart_after_s), as overspeed_margin
    retrain: str = "scratch"  # a round r >= 1: scratch (the paper) | finetune (from agent r-1, the options below)
    finetune_epochs: int = 3  # retrain="finetune": epochs of a round r >= 1, at a constant finetune_lr
    finetune_lr: float = 3e-5
    restart_share: float = 0.0  # retrain="finetune": a stop's frames drawn so this share says go (TrainOptions)
    brake_share: Optional[float] = None  # at most this share of a round r >= 1's frames brake (None: no limit)
    epochs: int = 10  # finetune: epochs per round
    batch_size: int = 64
    lr: float = 1e-4
    lr_step_epoch: int = 8  # lr x0.1 from this (1-based) epoch
    finetune_freeze: str = "bn"  # f_E in finetune mode: none (the paper) | bn (BatchNorm fixed: small CPU batches)
    train_precision: str = "auto"  # finetune on the CPU: auto | fp32 | bf16 (autocast); auto: bf16 where the CPU has
    # bf16 units (AMX / AVX512-BF16), else fp32, many times faster there (agents/hardware.py); CUDA always trains in
    # mixed precision
    head_epochs: int = 30  # frozen: epochs of the head on cached features (cheap)
    head_batch_size: int = 256
    head_lr: float = 1e-3
    head_lr_step_epoch: int = 24
    # c2. the "imitation BC (log-likelihood)" baseline rows: imitation's BC with its own loss (a Gaussian's
    # negative log-likelihood) on the round-0 demonstrations, the same network as these methods' rows, no DAgger
    bc_baseline: Tuple[str, ...] = ()  # methods that get the row (each in every mode of ``modes``)
    bc_epochs: int = 5
    bc_batch_size: int = 64
    bc_lr: float = 1e-3  # BC keeps one lr (no step schedule)
    # d. evaluation
    eval_seeds: Tuple[int, ...] = (0, 1, 2)  # env seeds (the paper: 3)
    curve_routes: Optional[int] = 4  # per-round curves on this many routes of each split (town-stratified; None: all)
    curve_seeds: Optional[Tuple[int, ...]] = None  # seeds of the per-round curves (None: eval_seeds)
    final_routes: Optional[int] = None  # last and best rounds on this many (None: all 50 + 26)
    eval_routes: Optional[Tuple[str, ...]] = None  # explicit route ids instead (each evaluated in the splits that hold it)
    eval_max_episode_steps: Optional[int] = None  # None: the Leaderboard's own ends
    workers: int = 2  # evaluation worker processes (0: in this process)
    episodes_per_worker: int = 8  # CILRS episodes per worker on one batched forward
    eval_precision: str = "auto"  # f_E's arithmetic when evaluating (benchmarks.evaluation.CILRSPolicy): auto | fp32 |
    # bf16; auto as train_precision (on CUDA: bf16 where the GPU supports it)
    ceilings: str = "files"  # files: the committed autopilot/coach results | rerun: run them at this scale | none
    traffic: str = DEFAULT_CONFIG["traffic"]  # the env's default (busy): carlalite_env.TRAFFIC names the levels
    seed: int = 0  # seeds demos, DAgger episodes, inits and minibatch order
    archive: bool = False  # copy each stage's small files (records, episode rows, frozen heads) to results/study_archive/<preset>
    device: str = "cpu"  # cpu | cuda (cuda: mixed precision)

    def __post_init__(self):
        from agents.cilrs.dagger import RETRAIN_CHOICES
        from agents.cilrs.model import POOL_CHOICES
        from agents.encoders import ARCHS, ENCODER_METHODS

        for k in ("methods", "extra_methods", "modes", "eval_seeds", "noise_steer_peak", "bc_baseline", "train_seeds"):
            object.__setattr__(self, k, tuple(getattr(self, k)))
        for k in ("train_routes", "eval_routes", "curve_seeds"):
            if getattr(self, k) is not None:
                object.__setattr__(self, k, tuple(getattr(self, k)))
        bad = [m for m in (*self.methods, *self.extra_methods, *self.bc_baseline) if m not in ENCODER_METHODS]
        if bad:
            raise ValueError(f"methods {bad}; valid: {list(ENCODER_METHODS)}")
        bad = [m for m in self.modes if m not in MODES]
        if bad or not self.modes:
            raise ValueError(f"modes {list(self.modes)}; valid: {list(MODES)}")
        if self.arch not in ARCHS:
            raise ValueError(f"arch={self.arch!r}; valid: {list(ARCHS)}")
        if self.traffic not in TRAFFIC:
            raise ValueError(f"traffic={self.traffic!r}; valid: {list(TRAFFIC)}")
        if self.ceilings not in ("files", "rerun", "none"):
            raise ValueError(f"ceilings={self.ceilings!r}; valid: ['files', 'rerun', 'none']")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device={self.device!r}; valid: ['cpu', 'cuda']")
        check_precision(self.train_precision, name="train_precision")
        check_precision(self.eval_precision, name="eval_precision")
        if self.finetune_freeze not in ("none", "bn"):
            raise ValueError(f"finetune_freeze={self.finetune_freeze!r}; valid: ['none', 'bn']")
        if self.bc_epochs < 1 or self.bc_batch_size < 1:
            raise ValueError("bc_epochs >= 1 and bc_batch_size >= 1 are required")
        if self.pool not in POOL_CHOICES:
            raise ValueError(f"pool={self.pool!r}; valid: {list(POOL_CHOICES)}")
        if self.retrain not in RETRAIN_CHOICES:
            raise ValueError(f"retrain={self.retrain!r}; valid: {list(RETRAIN_CHOICES)}")
        if not self.train_seeds or len(set(self.train_seeds)) != len(self.train_seeds):
            raise ValueError(f"train_seeds must be one or more distinct seeds, got {list(self.train_seeds)}")
        if self.brake_share is not None and not 0.0 < self.brake_share < 1.0:
            raise ValueError(f"brake_share must lie in (0, 1) or be None, got {self.brake_share}")
        if self.collect_envs < 1 or self.finetune_epochs < 1 or self.finetune_lr <= 0:
            raise ValueError("collect_envs >= 1, finetune_epochs >= 1 and finetune_lr > 0 are required")
        if self.rounds < 0 or self.demo_frames < 1 or self.dagger_steps < 1 or not self.eval_seeds:
            raise ValueError("rounds >= 0, demo_frames >= 1, dagger_steps >= 1 and one eval seed at least are required")

    @property
    def coach_path(self) -> Path:
        path = Path(self.coach)
        return path if path.is_absolute() else REPO_ROOT / path

    @property
    def home_name(self) -> str:
        return self.home or self.name

    @property
    def frame_cap(self) -> int:
        return max(1, int(round(self.frame_cap_fraction * self.demo_frames)))

    def with_overrides(self, **kw) -> "StudyPreset":
        return replace_checked(self, **kw)


PRESETS = {
    # Tiny on purpose: two methods, one round, one short route per split, 24 px images, one process (the two
    # smallest towns, Town01 and Town02, are built once); the agents cannot drive, the point is that every stage,
    # cache and resume runs on the real code; it evaluates in bf16 even where the CPU emulates it, so that code path
    # is tested everywhere (the sizes are tiny).
    "smoke": StudyPreset(name="smoke", methods=("random", "dino"), extra_methods=(), image_size=24,
                         demo_frames=40, train_routes=("Town01-train-00",), collect_max_episode_steps=20,
                         noise_start_prob=0.1, noise_burst_steps=4, rounds=1, dagger_steps=20, epochs=1,
                         batch_size=16, lr_step_epoch=1, head_epochs=2, head_batch_size=32, head_lr_step_epoch=2,
                         eval_seeds=(0,), eval_routes=("Town01-train-00", "Town02-test-00"),
                         eval_max_episode_steps=15, workers=0,
                         episodes_per_worker=4, ceilings="rerun", eval_precision="bf16",
                         bc_baseline=("random",), bc_epochs=1, bc_batch_size=16),
    # Sized from results/study_rates_lite.json (python -m benchmarks.study --preset lite --dry-run): the
    # paper's protocol (finetune), fine-tuned for 5 epochs a round, the lr x0.1 from epoch 4 (bf16 autocast and a
    # bf16 f_E in evaluation where the CPU has bf16 units: "auto"), plus one imitation BC (log-likelihood) row on the
    # supervised encoder. Frozen mode (the representation probe) is its own preset, lite-frozen, in the same run
    # folder: both together are over the 8 h a lite run may take (docs/study.md). supervised_scene (in-domain
    # labels) and dino_supinit (fractal labels, then DINO) are left out to save time; add them with
    # --set extra_methods=imagenet,supervised_scene,dino_supinit.
    "lite": StudyPreset(name="lite", modes=("finetune",), extra_methods=("imagenet",), demo_frames=10_000,
                        rounds=2, dagger_steps=3_000, epochs=5, lr_step_epoch=4, bc_baseline=("supervised",),
                        curve_routes=4, curve_seeds=(0,), episodes_per_worker=16, archive=True),
    "full": StudyPreset(name="full", extra_methods=EXTRA_METHODS, arch="resnet50", image_size=128,
                        demo_frames=100_000, collect_max_episode_steps=None, rounds=5, dagger_steps=100_000,
                        epochs=20, batch_size=256, lr_step_epoch=15, finetune_freeze="none", head_epochs=30,
                        curve_routes=None, final_routes=None, workers=4, episodes_per_worker=16, device="cuda"),
}
# The lite study on the recipe that drives (docs/cilrs.md; examples/train_cilrs_dagger.py's drive preset): f_E
# frozen, its un-pooled map cached, a spatial head; whole train routes twice with recovery noise (208k frames,
# 8 episodes in lockstep); one DAgger round fine-tuned from agent 0 with the braking share of the demonstrations and
# a stop's frames half go; the standstill rule; scored with the overspeed rule (2 m/s) and the restart rule (20 s);
# two training seeds per method. Its own run folder and archive.
PRESETS["lite-drive"] = StudyPreset(
    name="lite-drive", modes=("frozen",), extra_methods=(), demo_frames=208_000, demo_cover=True, collect_envs=8,
    collect_max_episode_steps=1200, rounds=1, dagger_steps=54_000, frame_cap_fraction=1.0, pool="spatial",
    standstill_rule=True, overspeed_margin=2.0, restart_after_s=20.0, head_epochs=10, head_batch_size=256, head_lr=3e-4,
    head_lr_step_epoch=8, retrain="finetune", finetune_epochs=3, finetune_lr=3e-5, restart_share=0.5, brake_share=0.32,
    train_seeds=(0, 1), curve_routes=4, curve_seeds=(0,), final_routes=12, episodes_per_worker=16, archive=True)
# The frozen-encoder rows at lite's scale (f_E fixed, features cached, the head trained in minutes): they share
# lite's demonstrations, encoders, run folder and archive.
PRESETS["lite-frozen"] = replace(PRESETS["lite"], name="lite-frozen", home="lite", modes=("frozen",))
