"""Vision encoders f_E and their SB3 feature extractors (docs/reference.md §1, §4, §5).

Every pre-training method gives the *same* torchvision ResNet backbone (paper §4: "exactly the same number
of parameters, only differ in the values"); only where its weights come from differs:

    imagenet          torchvision's ImageNet classification weights (a local file; nothing is downloaded)
    supervised        classification pre-training on an out-of-domain labelled corpus (pretraining/supervised.py
                      on an ImageFolder: the generated fractals of pretraining/fractal.py stand in for ImageNet)
    supervised_scene  classification pre-training on the simulator's 16 scene classes of driving frames
                      (pretraining/supervised.py on a pool; in-domain supervision)
    dino              official ``dino_resnet50_pretrain.pth`` or this project's DINO runs (pretraining/dino)
    dino_supinit      DINO on driving frames started from the shipped ``supervised`` encoder (pretraining/dino
                      --init supervised): out-of-domain labels first, then in-domain self-distillation (the
                      simulator exposure the paper's §5 proposes adding; docs/reference.md §8)
    vpr               this project's place-recognition pre-training (pretraining/vpr)
    random            torchvision's default initialisation

Shipped weights: ``agents/encoder_weights/<method>_<arch>.pth`` (half precision, cards in that folder's
README.md) are what ``make_encoder(method, arch)`` loads when no ``weights`` is given.

The backbone takes ImageNet-normalised float images (B, 3, H, W) and returns the global-average-pooled
feature vector (B, out_dim); its state-dict keys are torchvision's (``conv1.weight``, ``layer1.0...``)
without ``fc``, so official checkpoints load as they are.

Encoder checkpoint format (this project's own runs), a ``torch.save``'d dict::

    {"format": "leaderboardlite.encoder/1",   # version tag, checked on load
     "arch": "resnet18",                       # one of ARCHS
     "method": "dino",                         # one of ENCODER_METHODS
     "state_dict": {...},                      # backbone only, torchvision keys, no fc
     "meta": {...}}                            # free-form: run config, step, monitor figures

written atomically (temporary file + os.replace), read with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence
from urllib.parse import urlparse

import numpy as np
import torch
import torch.nn.functional as F
import torchvision
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from carlalite_env.atomic import atomic_path

ENCODER_METHODS = ("imagenet", "supervised", "supervised_scene", "dino", "dino_supinit", "vpr", "random")
SHIPPED_DIR = Path(__file__).resolve().parent / "encoder_weights"
ARCHS = ("resnet18", "resnet34", "resnet50")
FREEZE_CHOICES = ("none", "all", "bn", "0..5 (number of stages frozen: stem, layer1..layer4)")
CHECKPOINT_FORMAT = "leaderboardlite.encoder/1"

# All torchvision ResNets are trained on ImageNet-normalised inputs (weights.transforms()).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

_IMAGENET_WEIGHTS = {  # the recipe torchvision recommends per arch (V2 only exists for resnet50)
    "resnet18": "ResNet18_Weights.IMAGENET1K_V1",
    "resnet34": "ResNet34_Weights.IMAGENET1K_V1",
    "resnet50": "ResNet50_Weights.IMAGENET1K_V2",
}
_STAGES = ("stem", "layer1", "layer2", "layer3", "layer4")
STAGE_PREFIXES = (("conv1.", "bn1."), ("layer1.",), ("layer2.",), ("layer3.",), ("layer4.",))  # state-dict keys a stage owns


class ResNetBackbone(nn.Module):
    """A torchvision ResNet without its classifier: image -> pooled feature vector.

    Keeps torchvision's module names so state dicts are interchangeable with torchvision/DINO files.
    ``forward_map`` returns the layer4 feature map (used by VPR's GeM pooling).
    """

    def __init__(self, *, arch: str = "resnet18") -> None:
        super().__init__()
        _check_choice("arch", arch, ARCHS)
        net = getattr(torchvision.models, arch)(weights=None)
        self.arch = arch
        self.conv1, self.bn1, self.relu, self.maxpool = net.conv1, net.bn1, net.relu, net.maxpool
        self.layer1, self.layer2, self.layer3, self.layer4 = net.layer1, net.layer2, net.layer3, net.layer4
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.out_dim = net.fc.in_features  # 512 for resnet18/34, 2048 for resnet50

    def stages(self) -> list[nn.Module]:
        """The 5 stages in input order: stem (conv1+bn1), layer1..layer4."""
        return [nn.ModuleList([self.conv1, self.bn1]), self.layer1, self.layer2, self.layer3, self.layer4]

    def forward_map(self, x: torch.Tensor) -> torch.Tensor:  # written out: TorchScript compiles it (evaluation)
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))

    def forward_stages(self, x: torch.Tensor, start: int, stop: int) -> torch.Tensor:
        """Stages ``start..stop-1`` of 0..4 (stem incl. its ReLU and max-pool, layer1..layer4): a partly frozen
        encoder caches the output of its frozen stages and runs the rest (agents/cilrs/frozen.py)."""
        if not 0 <= start <= stop <= len(_STAGES):
            raise ValueError(f"stages {start}..{stop} out of 0..{len(_STAGES)} ({list(_STAGES)})")
        if start == 0 and stop > 0:
            x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4)[max(start, 1) - 1:stop - 1]:
            x = layer(x)
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.flatten(self.avgpool(self.forward_map(x)), 1)


class ImageNormalize(nn.Module):
    """(x - mean) / std per channel for float images in [0, 1], as the torchvision weights expect."""

    def __init__(self, *, mean: Sequence[float] = IMAGENET_MEAN, std: Sequence[float] = IMAGENET_STD) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, -1, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


# ---------------------------------------------------------------------------------------------------------
# Checkpoints


def save_encoder_checkpoint(
    path: str | os.PathLike,
    *,
    encoder: ResNetBackbone,
    method: str,
    meta: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``encoder`` in the project's encoder checkpoint format (module docstring), atomically."""
    _check_choice("method", method, ENCODER_METHODS)
    state = {k: v.detach().cpu() for k, v in encoder.state_dict().items()}
    payload = {
        "format": CHECKPOINT_FORMAT,
        "arch": encoder.arch,
        "method": method,
        "state_dict": state,
        "meta": _plain(dict(meta or {})),
    }
    return atomic_torch_save(payload, path)


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """torch.save to a temporary name in the same folder, then os.replace: a kill never leaves half a file."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return Path(path)


def load_encoder_checkpoint(path: str | os.PathLike) -> dict:
    """Read a project encoder checkpoint; raise ValueError if the file is another format."""
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if not (isinstance(obj, dict) and obj.get("format") == CHECKPOINT_FORMAT):
        raise ValueError(
            f"{path} is not a LeaderboardLite encoder checkpoint (expected a dict with format="
            f"{CHECKPOINT_FORMAT!r}, written by agents.encoders.save_encoder_checkpoint)"
        )
    return obj


def imagenet_weights_path(arch: str) -> Path:
    """Where torchvision would cache ``arch``'s ImageNet weights: torch.hub.get_dir()/checkpoints/<file>."""
    _check_choice("arch", arch, ARCHS)
    weights = torchvision.models.get_weight(_IMAGENET_WEIGHTS[arch])
    filename = os.path.basename(urlparse(weights.url).path)
    return Path(torch.hub.get_dir()) / "checkpoints" / filename


def shipped_weights_path(method: str, arch: str) -> Path:
    """Where the package keeps the shipped encoder of (method, arch): agents/encoder_weights/<method>_<arch>.pth."""
    return SHIPPED_DIR / f"{method}_{arch}.pth"


def default_weights_path(method: str, arch: str) -> Path:
    """The file ``make_encoder(method, arch)`` loads when no ``weights`` is given: torchvision's local ImageNet
    file for ``imagenet``, the shipped file for the project's methods (it may be absent)."""
    _check_choice("method", method, ENCODER_METHODS)
    if method == "random":
        raise ValueError("method='random' has no weights file")
    return imagenet_weights_path(arch) if method == "imagenet" else shipped_weights_path(method, arch)


def make_encoder(
    method: str,
    arch: str = "resnet18",
    weights: str | os.PathLike | None = None,
    **kw: Any,
) -> ResNetBackbone:
    """Build the ResNet backbone f_E for ``method`` and load its weights.

    Args:
        method: one of ENCODER_METHODS.
        arch: one of ARCHS.
        weights: checkpoint path. ``imagenet``: optional (defaults to torchvision's hub-cache file);
            ``dino``: the official ``dino_resnet50_pretrain.pth``-style state dict, a DINO training
            checkpoint (its ``teacher``), or a project encoder checkpoint; ``supervised``/``supervised_scene``/
            ``vpr``: a project encoder checkpoint; ``random``: must be None. None for a pre-trained method
            loads the shipped file ``shipped_weights_path(method, arch)`` when there is one.
        kw: ``seed`` (int) for a reproducible ``random`` init.
    """
    _check_choice("method", method, ENCODER_METHODS)
    _check_choice("arch", arch, ARCHS)
    unknown = set(kw) - {"seed"}
    if unknown:
        raise TypeError(f"make_encoder got unknown keyword(s) {sorted(unknown)}; valid: ['seed']")
    if method == "random":
        if weights is not None:
            raise ValueError("method='random' takes no weights (use 'supervised', 'dino' or 'vpr' for a file)")
        if kw.get("seed") is not None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(int(kw["seed"]))
                return ResNetBackbone(arch=arch)
        return ResNetBackbone(arch=arch)

    encoder = ResNetBackbone(arch=arch)
    if method == "imagenet":
        path = Path(weights) if weights is not None else default_weights_path(method, arch)
        if not path.is_file():
            url = torchvision.models.get_weight(_IMAGENET_WEIGHTS[arch]).url
            raise FileNotFoundError(
                f"ImageNet weights for {arch} not found at {path}. The package never downloads: "
                f"copy {_IMAGENET_WEIGHTS[arch]} ({url}) to {path}, or pass weights=<path to that file>."
            )
        state = _torch_load(path)
        _load_state(encoder, _drop_fc(state), path)
        return encoder

    if weights is None and default_weights_path(method, arch).is_file():
        weights = default_weights_path(method, arch)
    if weights is None:
        trainer = method.split("_")[0]  # supervised_scene -> pretraining.supervised, dino_supinit -> pretraining.dino
        raise ValueError(
            f"method={method!r} needs weights=<path to a checkpoint>: no shipped {shipped_weights_path(method, arch).name}"
            f" for arch={arch!r} (shipped: {[p.name for p in sorted(SHIPPED_DIR.glob('*.pth'))]}); write one with "
            f"python -m pretraining.{trainer}" + (" --init supervised" if method == "dino_supinit" else "")
            + (", or use the official dino_resnet50_pretrain.pth" if method == "dino" else "")
        )
    path = Path(weights)
    if not path.is_file():
        raise FileNotFoundError(f"{method} encoder checkpoint not found: {path}")
    obj = _torch_load(path)
    if isinstance(obj, dict) and obj.get("format") == CHECKPOINT_FORMAT:
        if obj["method"] != method:
            raise ValueError(f"{path} holds a {obj['method']!r} encoder, not {method!r}")
        if obj["arch"] != arch:
            raise ValueError(f"{path} holds a {obj['arch']} encoder, but arch={arch!r} was asked for")
        _load_state(encoder, obj["state_dict"], path)
    elif method == "dino":
        # Official DINO files: a plain backbone state dict, or a training checkpoint whose "teacher" holds
        # "module.backbone.*" / "head.*" keys (DINO's utils.load_pretrained_weights strips these the same way).
        state = obj["teacher"] if isinstance(obj, dict) and "teacher" in obj else obj
        state = {_strip(k, ("module.", "backbone.")): v for k, v in state.items()}
        state = {k: v for k, v in state.items() if not k.startswith("head.")}
        _load_state(encoder, _drop_fc(state), path)
    else:
        raise ValueError(
            f"{path} is not a LeaderboardLite encoder checkpoint; method={method!r} only loads files written by "
            f"agents.encoders.save_encoder_checkpoint (format {CHECKPOINT_FORMAT!r})"
        )
    return encoder


def dilate_last_stage(encoder: ResNetBackbone) -> ResNetBackbone:
    """Run layer4 at layer3's resolution (output stride 16 instead of 32), in place, with the same weights.

    The dilated-ResNet change (Yu & Koltun's dilated residual networks; torchvision's
    ``replace_stride_with_dilation`` for the last stage): layer4's stride-2 convolutions get stride 1, and the
    3x3 convolutions of its later blocks a dilation of 2, so each filter sees the image region it saw in
    pre-training while the map has twice the rows and columns (4 x 8 instead of 2 x 4 at 64 x 114). torchvision
    refuses dilation in BasicBlock's constructor, so the convolutions are changed after it; the state dict is
    unchanged, so any pre-trained file loads into the dilated backbone as it is.
    """
    for b, block in enumerate(encoder.layer4):
        for m in block.modules():
            if not isinstance(m, nn.Conv2d):
                continue
            if m.stride == (2, 2):
                m.stride = (1, 1)
            elif b > 0 and m.kernel_size == (3, 3):
                m.dilation, m.padding = (2, 2), (2, 2)
    return encoder


def freeze_encoder(encoder: ResNetBackbone, freeze: str | int) -> list[nn.Module]:
    """Freeze part of ``encoder`` in place; return the modules that must stay in eval mode.

    ``"none"``: train everything. ``"all"``: no gradient and BN statistics fixed (a fixed feature extractor).
    ``"bn"``: only the BatchNorm layers are fixed (affine and running stats), the usual fine-tuning choice for
    small batches. An int k in 0..5: the first k stages (stem, layer1..layer4) are fixed, the rest train.
    """
    stages = encoder.stages()
    if isinstance(freeze, str) and freeze.isdigit():
        freeze = int(freeze)
    if freeze == "none" or freeze == 0:
        return []
    if freeze == "all":
        freeze = len(stages)
    if freeze == "bn":
        bns = [m for m in encoder.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        for m in bns:
            m.requires_grad_(False)
        return bns
    if isinstance(freeze, int) and not isinstance(freeze, bool) and 0 <= freeze <= len(stages):
        frozen = stages[:freeze]
        for m in frozen:
            m.requires_grad_(False)
        return frozen
    raise ValueError(f"freeze={freeze!r} is not valid; choose one of {FREEZE_CHOICES}")


# ---------------------------------------------------------------------------------------------------------
# SB3 feature extractors


class CameraEncoderExtractor(BaseFeaturesExtractor):
    """f_E(camera) [+ f_M(speed, command)] for SB3 policies on the LeaderboardLite Dict observation.

    The camera is normalised as the encoder expects (ImageNet mean/std), optionally resized, and encoded by
    ``make_encoder(method, arch, weights)``. With ``use_measurements`` the speed and the one-hot command go
    through CILRS's f_M (2 FC layers of 128, ReLU; docs/reference.md §1) and are concatenated to the image feature.

    Pixel scale: SB3's ``preprocess_obs`` already divides a uint8 image Box by 255 when the policy's
    ``normalize_images`` is True (its default), so pass ``normalize_images`` equal to the policy's. A raw uint8
    tensor (calls outside SB3) is always divided by 255 here. The camera may arrive channels-last
    (H, W, 3) or channels-first (3, H, W) (SB3 wraps the env in VecTransposeImage); both are read from the
    space's shape.

    Args (keyword-only):
        method, arch, weights: passed to ``make_encoder``.
        freeze: "none" | "all" | "bn" | k (stages frozen), see ``freeze_encoder``.
        image_size: None keeps the camera size; an int resizes the shorter side to it (aspect kept, like
            torchvision's Resize); (h, w) resizes exactly. 96 or 128 keeps a CPU run affordable (docs/reference.md §6).
        use_measurements: concatenate f_M(speed, one-hot command).
        normalize_images: must equal the policy's ``normalize_images``.
        camera_key: observation key of the image.
        measurement_keys: keys fed to f_M (those absent from the space are skipped).
        measurement_dim: width of f_M's 2 FC layers (CILRS: 128).
        seed: init seed for method="random".
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        *,
        method: str = "imagenet",
        arch: str = "resnet18",
        weights: str | os.PathLike | None = None,
        freeze: str | int = "none",
        image_size: int | Sequence[int] | None = None,
        use_measurements: bool = True,
        normalize_images: bool = True,
        camera_key: str = "camera",
        measurement_keys: Sequence[str] = ("speed", "command"),
        measurement_dim: int = 128,
        seed: int | None = None,
    ) -> None:
        if not isinstance(observation_space, spaces.Dict) or camera_key not in observation_space.spaces:
            raise ValueError(f"CameraEncoderExtractor needs a Dict observation space with a {camera_key!r} key")
        cam = observation_space[camera_key]
        if not (isinstance(cam, spaces.Box) and len(cam.shape) == 3 and 3 in (cam.shape[0], cam.shape[-1])):
            raise ValueError(f"{camera_key!r} must be a Box of shape (3, H, W) or (H, W, 3), got {cam}")
        meas = [k for k in measurement_keys if k in observation_space.spaces] if use_measurements else []
        if use_measurements and not meas:
            raise ValueError(f"use_measurements=True but none of {list(measurement_keys)} is in the observation space")
        meas_in = sum(_flat_dim(observation_space[k]) for k in meas)

        encoder = make_encoder(method, arch, weights, **({"seed": seed} if seed is not None else {}))
        super().__init__(observation_space, features_dim=encoder.out_dim + (measurement_dim if meas else 0))
        self.method, self.arch = method, arch
        self.camera_key = camera_key
        self.channels_first = cam.shape[0] == 3 and cam.shape[-1] != 3
        self.normalize_images = normalize_images
        self.image_size = _resize_target(image_size, cam.shape[1:] if self.channels_first else cam.shape[:2])
        self.normalize = ImageNormalize()
        self.encoder = encoder
        self._eval_modules = freeze_encoder(encoder, freeze)
        self.measurement_keys = meas
        self._meas_spaces = {k: observation_space[k] for k in meas}
        self.measurement_mlp = (
            nn.Sequential(
                nn.Linear(meas_in, measurement_dim), nn.ReLU(), nn.Linear(measurement_dim, measurement_dim), nn.ReLU()
            )
            if meas
            else None
        )

    def train(self, mode: bool = True) -> "CameraEncoderExtractor":
        super().train(mode)
        for m in self._eval_modules:  # frozen BN keeps its running statistics
            m.eval()
        return self

    def encode_image(self, camera: torch.Tensor) -> torch.Tensor:
        x = camera
        if not self.channels_first:
            x = x.permute(0, 3, 1, 2)
        if x.dtype == torch.uint8 or not self.normalize_images:
            x = x.float() / 255.0
        x = x.float()
        if self.image_size is not None and tuple(x.shape[-2:]) != self.image_size:
            x = F.interpolate(x, size=self.image_size, mode="bilinear", align_corners=False, antialias=True)
        return self.encoder(self.normalize(x))

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        feat = self.encode_image(observations[self.camera_key])
        if self.measurement_mlp is None:
            return feat
        parts = [_as_float_input(observations[k], self._meas_spaces[k]) for k in self.measurement_keys]
        return torch.cat([feat, self.measurement_mlp(torch.cat(parts, dim=1))], dim=1)


# ---------------------------------------------------------------------------------------------------------
# helpers


def _check_choice(name: str, value: Any, choices: Sequence[str]) -> None:
    if value not in choices:
        raise ValueError(f"{name}={value!r} is not valid; choose one of {list(choices)}")


def _torch_load(path: Path) -> Any:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a pickle with code in it, or not a torch file at all
        raise ValueError(f"could not read {path} with torch.load(weights_only=True): {e}") from e


def _drop_fc(state: Mapping[str, torch.Tensor]) -> dict:
    return {k: v for k, v in state.items() if not k.startswith("fc.")}


def _strip(key: str, prefixes: Sequence[str]) -> str:
    for p in prefixes:
        if key.startswith(p):
            key = key[len(p):]
    return key


def _load_state(encoder: nn.Module, state: Mapping[str, torch.Tensor], path: Path) -> None:
    """Strict load with an error that names the offending keys (first few of each kind)."""
    if not isinstance(state, Mapping):
        raise ValueError(f"{path}: expected a state dict, got {type(state).__name__}")
    own = encoder.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong_shape = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if missing or unexpected or wrong_shape:
        show = lambda keys: f"{keys[:8]}{' ...' if len(keys) > 8 else ''} ({len(keys)})"  # noqa: E731
        raise ValueError(
            f"{path} does not match a {getattr(encoder, 'arch', '')} backbone: missing keys {show(missing)}, "
            f"unexpected keys {show(unexpected)}, wrong shapes {show(wrong_shape)}"
        )
    encoder.load_state_dict(state, strict=True)


def _plain(obj: Any) -> Any:
    """Make ``meta`` loadable with weights_only=True: only str/int/float/bool/None/list/dict."""
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (np.generic,)):
        return obj.item()
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    return str(obj)


def _flat_dim(space: spaces.Space) -> int:
    if isinstance(space, spaces.Discrete):
        return int(space.n)
    if isinstance(space, spaces.Box):
        return int(np.prod(space.shape))
    raise ValueError(f"measurement space {space} is not a Box or Discrete")


def _as_float_input(x: torch.Tensor, space: spaces.Space) -> torch.Tensor:
    """SB3 hands Discrete as a float one-hot already; a raw integer index (outside SB3) is one-hot encoded."""
    if isinstance(space, spaces.Discrete):
        if x.dtype.is_floating_point and x.shape[-1] == space.n:
            return x.reshape(x.shape[0], -1)
        return F.one_hot(x.long().reshape(-1), num_classes=int(space.n)).float()
    return x.float().reshape(x.shape[0], -1)


def _resize_target(image_size: int | Sequence[int] | None, hw: Sequence[int]) -> tuple[int, int] | None:
    if image_size is None:
        return None
    if isinstance(image_size, int):
        h, w = int(hw[0]), int(hw[1])
        scale = image_size / min(h, w)
        return (max(1, round(h * scale)), max(1, round(w * scale)))
    h, w = image_size
    return (int(h), int(w))
