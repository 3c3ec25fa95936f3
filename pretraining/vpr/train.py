"""Visual place recognition pre-training of a ResNet backbone on pooled frames (VPRPre; docs/reference.md §5).

descriptor = L2-normalise(GeM(backbone layer4 map)); triplet margin loss with the nearest positive from
another drive and the hardest negatives (pretraining/vpr/mining.py). Sampling: the anchors are the training
frames that have a positive on another drive (within ``pos_radius_m`` and ``pos_max_yaw_deg``, found once per
run); each epoch draws ``queries_per_epoch`` of them, refreshes the descriptors of those queries, all their
positives and ``bank_size`` random training frames with the current model, and mines the hardest negatives
(> ``neg_radius_m`` away) from that bank, so an epoch has ``queries_per_epoch // batch_size`` steps however
few revisits a random bank would hold. Monitor: Recall@1/5/10 of held-out drives (queries) against the training
drives (the database, i.e. the map), positives within ``eval_radius_m``. Output folder::

    checkpoint.pth   training state incl. the epoch's mined triplets (resume: rerun the same command)
    log.csv loss.png recall.png
    encoder.pth      the backbone, agents.encoders checkpoint format, method "vpr" (the agent pools it by
                     global average, as VPRPre, docs/reference.md §5)

As DINO's main_dino.py: setup_vpr builds the run, train_one_epoch mines and trains one epoch and returns its
stats; the run scaffolding (resume, checkpoints, export) is pretraining/run.py.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from agents.encoders import ARCHS, ResNetBackbone
from pretraining import common
from pretraining.pool import ImagePool, PoolDataset, split_by_episode
from pretraining.run import TrainingRun, last_step, mean_stats, preset_config
from pretraining.transforms import EvalTransform, TrainTransform
from pretraining.vpr.gem import GeM
from pretraining.vpr.loss import TripletMarginLoss
from pretraining.vpr.mining import hardest, negative_mask, positive_mask
from pretraining.vpr.recall import recall_at_k


from carlalite_env.cli import option

_opt = option  # a field with its help text (carlalite_env/cli.py)


@dataclasses.dataclass
class VPRConfig:
    """Options of a VPR run (defaults: the `cpu` preset's scale)."""

    pool: str | None = _opt(None, "image pool folder; needs revisits: several drives over the same places")
    out: str = _opt("runs/vpr", "output folder: checkpoint.pth, log.csv, loss.png, recall.png, encoder.pth")
    arch: str = _opt("resnet18", f"backbone, one of {list(ARCHS)}; the paper uses resnet50")
    init: str = _opt("random", "backbone init: 'random', 'imagenet' (VPRPre starts from ImageNet; needs the local file) or "
                               "'supervised' (the shipped fractal-supervised encoder)")
    image_size: int = _opt(72, "shorter side [px] of training frames (use the agent's image_size; 72 = the 72x128 pool as is)")
    gem_p: float = _opt(3.0, "initial GeM exponent p (learnt); 1 = average pooling, large = max pooling")
    margin: float = _opt(math.sqrt(0.1), "triplet margin on L2-normalised descriptors; sqrt(0.1) as SegVPR, 0.1 as NetVLAD")
    pos_radius_m: float = _opt(3.0, "a positive is within this distance [m] (VPRPre: 3 m) ...")
    pos_max_yaw_deg: float = _opt(30.0, "... and this heading difference [deg], on another drive")
    neg_radius_m: float = _opt(25.0, "a negative is farther than this [m] (or in another town)")
    n_negatives: int = _opt(5, "hard negatives per query (NetVLAD: 10); more = harder, slower steps")
    bank_size: int = _opt(1000, "random training frames whose descriptors are refreshed each epoch to mine hard negatives "
                                "from (NetVLAD samples 1000); more = harder negatives, slower mining")
    queries_per_epoch: int = _opt(256, "triplet queries per epoch, drawn from the training frames that have a positive on "
                                       "another drive; steps per epoch = this // batch_size")
    epochs: int = _opt(6, "epochs (each refreshes the descriptor bank and re-mines the triplets with the current model)")
    recall_every_epochs: int = _opt(3, "Recall@K of the held-out drives every this many epochs (and at the end); each "
                                       "encodes the whole database, about a minute on 2 CPU cores for a 5000-frame pool")
    max_steps: int | None = _opt(None, "stop after this many steps in all")
    batch_size: int = _opt(8, "queries per step; each brings 1 positive + n_negatives images")
    lr: float = _opt(1e-4, "Adam learning rate (the VPR benchmarks use 1e-5 when fine-tuning from ImageNet)")
    weight_decay: float = _opt(0.0, "Adam weight decay")
    held_out_fraction: float = _opt(0.25, "fraction of drives held out as Recall@K queries")
    eval_radius_m: float = _opt(5.0, "a retrieved database frame is correct within this distance [m] (and pos_max_yaw_deg)")
    ckpt_every_steps: int = _opt(50, "write checkpoint.pth every this many steps (and at each epoch end)")
    num_workers: int = _opt(0, "DataLoader workers")
    device: str = _opt("auto", "'auto' (cuda if available), 'cpu', 'cuda', ...")
    amp: bool = _opt(True, "float16 autocast + GradScaler on CUDA; ignored on CPU")
    seed: int = _opt(0, "seed of init, mining, held-out split")


PRESETS: dict[str, dict[str, Any]] = {
    "smoke": dict(_doc="resnet18 at 64 px, 3 negatives, 2 epochs x 8 steps, recall each epoch: a few minutes on 2 CPU cores", arch="resnet18",
                  image_size=64, n_negatives=3, bank_size=200, queries_per_epoch=64, epochs=2, batch_size=8, lr=3e-4,
                  recall_every_epochs=1, ckpt_every_steps=10),
    "cpu": dict(_doc="resnet18 at 72 px, 5 negatives, 6 epochs x 32 steps, recall every 3 epochs: 11 min (682 s) on "
                     "a 5000-frame pool, 2 shared CPU cores (pretraining/README.md)", arch="resnet18", image_size=72, n_negatives=5,
                bank_size=1000, queries_per_epoch=256, epochs=6, batch_size=8, lr=3e-4, recall_every_epochs=3),
    "lite": dict(_doc="resnet18 at 72 px, 5 negatives, 30 epochs x 32 steps, recall every 3 epochs: the cpu preset run "
                      "to its plateau on a 16000-frame pool (pretraining/README.md)", arch="resnet18", image_size=72,
                 n_negatives=5, bank_size=1000, queries_per_epoch=256, epochs=30, batch_size=8, lr=3e-4,
                 recall_every_epochs=3),
    "paper": dict(_doc="resnet50 + GeM p=3, margin sqrt(0.1), positives 3 m (docs/reference.md §5); size/epochs our choice; GPU",
                  arch="resnet50", init="imagenet", image_size=224, n_negatives=10, bank_size=1000,
                  queries_per_epoch=5000, epochs=20, batch_size=16, lr=1e-5, num_workers=8),
}


def config_from_preset(name: str, **overrides: Any) -> VPRConfig:
    return preset_config(VPRConfig, PRESETS, name, **overrides)


class VPRNet(nn.Module):
    """Image -> L2-normalised GeM descriptor of the backbone's layer4 map."""

    def __init__(self, *, backbone: ResNetBackbone, gem_p: float = 3.0) -> None:
        super().__init__()
        self.backbone = backbone
        self.pool = GeM(p=gem_p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.pool(self.backbone.forward_map(x)), dim=-1)


class TripletDataset(Dataset):
    """Row i of ``triplets`` (pool indices: query, positive, negatives...) -> ((2 + n, 3, H, W), 0)."""

    def __init__(self, pool: ImagePool, triplets: np.ndarray, *, transform: Any) -> None:
        self.pool, self.triplets, self.transform = pool, triplets, transform

    def __len__(self) -> int:
        return len(self.triplets)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, int]:
        return torch.stack([self.transform(np.array(self.pool.image(int(j)))) for j in self.triplets[i]]), 0


def anchor_positives(pool: ImagePool, indices: np.ndarray, *, cfg: VPRConfig, chunk: int = 1024) -> dict[int, np.ndarray]:
    """{pool index: pool indices of its positives} for the ``indices`` frames that have at least one.

    Positives are frames of *another drive* among ``indices`` within ``pos_radius_m`` and ``pos_max_yaw_deg``
    (docs/reference.md §5). Only these frames can anchor a triplet, so an epoch's queries are drawn from them rather
    than from a random bank that may hold few same-place pairs. Computed once per run, in query chunks so a
    large pool never builds the full N x N mask.
    """
    indices = np.asarray(indices)
    poses, towns, eps = pool.poses()[indices], pool.column("town")[indices], pool.column("episode")[indices]
    out: dict[int, np.ndarray] = {}
    for a in range(0, len(indices), chunk):
        b = slice(a, a + chunk)
        pos = positive_mask(poses[b], poses, query_towns=towns[b], db_towns=towns, query_episodes=eps[b],
                            db_episodes=eps, radius_m=cfg.pos_radius_m, max_yaw_rad=np.deg2rad(cfg.pos_max_yaw_deg))
        for i in np.flatnonzero(pos.any(axis=1)):
            out[int(indices[a + i])] = indices[np.flatnonzero(pos[i])]
    return out


def epoch_frames(
    *, anchors: dict[int, np.ndarray], train_idx: np.ndarray, cfg: VPRConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(queries, bank) of one epoch: ``queries_per_epoch`` anchors, and the sorted frames whose descriptors
    to refresh: the queries, all their positives, and ``bank_size`` random training frames to mine
    negatives from (NetVLAD samples its negatives' pool the same way)."""
    keys = np.fromiter(anchors, dtype=np.int64, count=len(anchors))
    if len(keys) == 0:
        raise ValueError("no training frame has a positive from another drive within pos_radius_m; collect "
                         "revisits (several drives of the same routes) or raise pos_radius_m")
    queries = rng.choice(keys, size=min(cfg.queries_per_epoch, len(keys)), replace=False)
    negatives = rng.choice(train_idx, size=min(cfg.bank_size, len(train_idx)), replace=False)
    bank = np.unique(np.concatenate([queries, *[anchors[int(q)] for q in queries], negatives]))
    return queries, bank


def mine_triplets(
    *, pool: ImagePool, queries: np.ndarray, bank: np.ndarray, descriptors: torch.Tensor,
    anchors: dict[int, np.ndarray], cfg: VPRConfig,
) -> np.ndarray:
    """(Q', 2 + n_negatives) pool indices: query, nearest positive of another drive, hardest negatives.

    ``bank`` are the pool indices whose current ``descriptors`` are cached (it holds every query's positives,
    epoch_frames); negatives are bank frames farther than ``neg_radius_m`` (or in another town). Queries
    without a negative in the bank are dropped.
    """
    poses, towns = pool.poses(), pool.column("town")
    where = {int(j): k for k, j in enumerate(bank)}
    qpos = np.array([where[int(q)] for q in queries])
    pos = np.zeros((len(queries), len(bank)), dtype=bool)
    for i, q in enumerate(queries):
        pos[i, [where[int(j)] for j in anchors[int(q)]]] = True
    neg = negative_mask(poses[queries], poses[bank], query_towns=towns[queries], db_towns=towns[bank],
                        radius_m=cfg.neg_radius_m)
    ok = neg.any(axis=1)
    if not ok.any():
        raise ValueError("no query has a negative in the bank; raise bank_size or lower neg_radius_m")
    qd = descriptors[qpos[ok]]
    p = hardest(qd, descriptors, pos[ok], n=1)[:, 0]  # nearest positive: NetVLAD's best positive
    n = hardest(qd, descriptors, neg[ok], n=cfg.n_negatives)
    return np.concatenate([queries[ok][:, None], bank[p.numpy()][:, None], bank[n.numpy()]], axis=1)


def _descriptors(model: nn.Module, pool: ImagePool, indices: np.ndarray, *, size: int, device: torch.device) -> torch.Tensor:
    ds = PoolDataset(pool, transform=EvalTransform(size=size), indices=indices)
    feats, _ = common.extract_features(model, DataLoader(ds, batch_size=64), device=device)
    return feats


def evaluate_recall(model: nn.Module, pool: ImagePool, *, db_idx: np.ndarray, query_idx: np.ndarray, cfg: VPRConfig,
                    device: torch.device) -> dict[int, float]:
    """Recall@1/5/10 of ``query_idx`` frames against the ``db_idx`` database (module docstring)."""
    poses, towns, eps = pool.poses(), pool.column("town"), pool.column("episode")
    positives = positive_mask(poses[query_idx], poses[db_idx], query_towns=towns[query_idx], db_towns=towns[db_idx],
                              query_episodes=eps[query_idx], db_episodes=eps[db_idx], radius_m=cfg.eval_radius_m,
                              max_yaw_rad=np.deg2rad(cfg.pos_max_yaw_deg))
    keep = positives.any(axis=1)  # queries without a true positive do not count (recall_at_k), so skip encoding them
    if not keep.any():
        raise ValueError("no held-out frame has a true positive in the database; widen eval_radius_m or collect revisits")
    db = _descriptors(model, pool, db_idx, size=cfg.image_size, device=device)
    qd = _descriptors(model, pool, np.asarray(query_idx)[keep], size=cfg.image_size, device=device)
    return recall_at_k(qd, db, positives[keep], ks=(1, 5, 10))


LOG_FIELDS = ["step", "epoch", "loss", "active_triplets", "gem_p", "images_per_s", "recall@1", "recall@5", "recall@10"]


@dataclasses.dataclass(kw_only=True)
class VPRTraining:
    """What setup_vpr builds and train_one_epoch trains.

    Not frozen: ``epoch``, ``step_in_epoch`` and the epoch's mined ``triplets`` (None: mine them at the epoch's
    start) move as it trains, and every checkpoint holds them, so a resumed epoch trains on the same triplets."""

    cfg: VPRConfig
    run: TrainingRun
    pool: ImagePool
    train_idx: np.ndarray  # the database drives (the map) ...
    held_idx: np.ndarray  # ... and the held-out query drives of the Recall@K monitor
    model: VPRNet
    loss_fn: TripletMarginLoss
    optimizer: torch.optim.Optimizer
    scaler: torch.amp.GradScaler
    anchors: dict[int, np.ndarray]
    train_transform: TrainTransform
    last_step: int
    epoch: int = 0
    step_in_epoch: int = 0
    triplets: np.ndarray | None = None

    def save(self) -> None:
        self.run.save(epoch=self.epoch, step_in_epoch=self.step_in_epoch,
                      triplets=torch.from_numpy(self.triplets) if self.triplets is not None else None)


def setup_vpr(cfg: VPRConfig) -> VPRTraining:
    """Pool split, model, loss, optimiser and the anchors with positives; resumed from OUT/checkpoint.pth."""
    if cfg.pool is None:
        raise ValueError("VPR needs pool= (poses come from the pool's records)")
    run = TrainingRun(cfg)
    pool = ImagePool(cfg.pool)
    train_idx, held_idx = split_by_episode(pool, held_out_fraction=cfg.held_out_fraction,
                                           rng=np.random.default_rng(cfg.seed))
    model = VPRNet(backbone=common.initial_backbone(cfg.arch, cfg.init), gem_p=cfg.gem_p).to(run.device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=run.use_amp)
    anchors = anchor_positives(pool, train_idx, cfg=cfg)
    steps_epoch = max(1, min(cfg.queries_per_epoch, len(anchors)) // cfg.batch_size)
    t = VPRTraining(cfg=cfg, run=run, pool=pool, train_idx=train_idx, held_idx=held_idx, model=model,
                    loss_fn=TripletMarginLoss(margin=cfg.margin), optimizer=optimizer, scaler=scaler, anchors=anchors,
                    train_transform=TrainTransform(size=cfg.image_size),
                    last_step=last_step(total_steps=cfg.epochs * steps_epoch, max_steps=cfg.max_steps))
    ckpt = run.resume(log_fields=LOG_FIELDS, model=model, optimizer=optimizer, scaler=scaler)
    if ckpt is not None:
        t.epoch, t.step_in_epoch = int(ckpt["epoch"]), int(ckpt["step_in_epoch"])
        t.triplets = ckpt["triplets"].numpy() if ckpt["triplets"] is not None else None
    return t


def log_recall(t: VPRTraining) -> dict[int, float]:
    """Recall@1/5/10 of the held-out drives now, written to the log."""
    r = evaluate_recall(t.model, t.pool, db_idx=t.train_idx, query_idx=t.held_idx, cfg=t.cfg, device=t.run.device)
    t.run.log.write(step=t.run.step, epoch=t.epoch, **{f"recall@{k}": f"{v:.4f}" for k, v in r.items()})
    return r


def train_one_epoch(t: VPRTraining, *, bar: tqdm) -> dict[str, float]:
    """Train the rest of epoch ``t.epoch`` (or up to the run's last step), as main_dino's train_one_epoch.

    At the epoch's start, refresh the descriptor bank with the current model and mine the triplets (NetVLAD
    practice); one log row per step; checkpoint.pth when due and at the end; Recall@K when the epoch is done
    and one is due. Returns the mean of the per-step figures it logged (steps, loss, active triplets) and the
    recall@k it logged, if any."""
    cfg, run, model, optimizer = t.cfg, t.run, t.model, t.optimizer
    if t.triplets is None:
        queries, bank = epoch_frames(anchors=t.anchors, train_idx=t.train_idx, cfg=cfg,
                                     rng=np.random.default_rng([cfg.seed, t.epoch]))
        desc = _descriptors(model, t.pool, bank, size=cfg.image_size, device=run.device)
        t.triplets = mine_triplets(pool=t.pool, queries=queries, bank=bank, descriptors=desc, anchors=t.anchors, cfg=cfg)
        t.step_in_epoch = 0
    n_batches = len(t.triplets) // cfg.batch_size
    ds = TripletDataset(t.pool, t.triplets[t.step_in_epoch * cfg.batch_size:n_batches * cfg.batch_size],
                        transform=t.train_transform)
    model.train()
    stats: list[dict[str, float]] = []
    t0 = time.perf_counter()
    for x, _ in DataLoader(ds, batch_size=cfg.batch_size, num_workers=cfg.num_workers, drop_last=True):
        b, m = x.shape[:2]
        with torch.autocast(device_type=run.device.type, dtype=torch.float16, enabled=run.use_amp):
            d = model(x.to(run.device).flatten(0, 1)).float().view(b, m, -1)
            loss = t.loss_fn(query=d[:, 0], positive=d[:, 1], negatives=d[:, 2:])
        optimizer.zero_grad(set_to_none=True)
        t.scaler.scale(loss).backward()
        t.scaler.step(optimizer)
        t.scaler.update()
        with torch.no_grad():
            d_pos = (d[:, 0] - d[:, 1]).norm(dim=-1, keepdim=True)
            active = float(((d_pos - (d[:, :1] - d[:, 2:]).norm(dim=-1) + cfg.margin) > 0).float().mean())
        run.step += 1
        t.step_in_epoch += 1
        dt, t0 = time.perf_counter() - t0, time.perf_counter()
        run.log.write(step=run.step, epoch=t.epoch, loss=f"{loss.item():.5f}", active_triplets=f"{active:.3f}",
                      gem_p=f"{model.pool.p.item():.3f}", images_per_s=f"{b * m / dt:.1f}")
        stats.append({"loss": loss.item(), "active_triplets": active})
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.3f}", active=f"{active:.2f}")
        if run.step % cfg.ckpt_every_steps == 0:
            t.save()
        if run.step >= t.last_step:
            break
    recall: dict[int, float] = {}
    if t.step_in_epoch >= n_batches:  # epoch done: the next one re-mines
        t.epoch, t.triplets, t.step_in_epoch = t.epoch + 1, None, 0
        if t.epoch % cfg.recall_every_epochs == 0 or t.epoch == cfg.epochs:
            recall = log_recall(t)
    t.save()
    return {**mean_stats(stats), **{f"recall@{k}": v for k, v in recall.items()}}


def train_vpr(cfg: VPRConfig, *, progress: bool = True) -> dict:
    """Run (or resume) VPR pre-training; return a summary (losses, recalls, paths)."""
    t = setup_vpr(cfg)
    run = t.run
    recall_step = None  # the step of this process's last Recall@K
    if run.step == 0:
        log_recall(t)
        recall_step = 0
    bar = run.progress_bar(total=t.last_step, desc="vpr", enabled=progress)
    while t.epoch < cfg.epochs and run.step < t.last_step:
        if "recall@1" in train_one_epoch(t, bar=bar):
            recall_step = run.step
    bar.close()
    if recall_step != run.step:  # the run ends with a Recall@K of its final model
        log_recall(t)
        t.save()

    rows = run.log.read()
    common.plot_curves(rows, x="step", ys=["loss"], path=run.out / "loss.png", title="VPR triplet loss")
    common.plot_curves(rows, x="step", ys=["recall@1", "recall@5", "recall@10"], path=run.out / "recall.png",
                       title="Recall@K, held-out drives vs training drives")
    rec_rows = [(int(r["step"]), {k: float(r[f"recall@{k}"]) for k in (1, 5, 10)}) for r in rows if r["recall@1"]]
    return run.finish(rows, encoder=t.model.backbone, method="vpr",
                      meta={"gem_p": t.model.pool.p.item(), "recall": rec_rows[-1][1]}, summary={"recall": rec_rows})
