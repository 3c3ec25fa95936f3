"""Visual place recognition pre-training (VPRPre; docs/reference.md §5): GeM, triplet loss, mining, Recall@K, trainer."""

from pretraining.vpr.gem import GeM
from pretraining.vpr.loss import TripletMarginLoss
from pretraining.vpr.mining import hardest, negative_mask, positive_mask
from pretraining.vpr.recall import recall_at_k
from pretraining.vpr.train import PRESETS, VPRConfig, VPRNet, config_from_preset, train_vpr

__all__ = ["GeM", "PRESETS", "TripletMarginLoss", "VPRConfig", "VPRNet", "config_from_preset", "hardest",
           "negative_mask", "positive_mask", "recall_at_k", "train_vpr"]
