"""DINO pre-training (paper §3.1): loss, head, multi-crop transform, trainer."""

from pretraining.dino.head import DINOHead
from pretraining.dino.loss import DINOLoss
from pretraining.dino.train import PRESETS, DINOConfig, config_from_preset, train_dino
from pretraining.dino.transform import DINOTransform

__all__ = ["DINOConfig", "DINOHead", "DINOLoss", "DINOTransform", "PRESETS", "config_from_preset", "train_dino"]
