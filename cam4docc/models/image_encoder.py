"""Image encoder: a torchvision trunk (ResNet, or MobileNetV3 for tiny models) + torchvision's
FeaturePyramidNetwork, its four levels (strides 4..32) resampled to one feature stride and
concatenated (the reference's 4 x 128 = 512 channels at stride 16)."""

from __future__ import annotations

import collections
import os

import torch
import torch.nn.functional as F
import torchvision
from torch import nn
from torchvision.ops import FeaturePyramidNetwork

from cam4docc.config import ConfigError
from cam4docc.models.config import ModelConfig
from cam4docc.models.registry import IMAGE_ENCODERS
from cam4docc.models.weights_file import load_weights_file

#: torchvision constructor and the channels of the stride-4, 8, 16, 32 levels of each trunk.
_TRUNKS = {
    "resnet18": (torchvision.models.resnet18, (64, 128, 256, 512)),
    "resnet34": (torchvision.models.resnet34, (64, 128, 256, 512)),
    "resnet50": (torchvision.models.resnet50, (256, 512, 1024, 2048)),
    "resnet101": (torchvision.models.resnet101, (256, 512, 1024, 2048)),
    "mobilenet_v3_small": (torchvision.models.mobilenet_v3_small, (16, 24, 48, 576)),
}
#: MobileNetV3-small ``features`` indices that end the stride-4, 8, 16, 32 levels.
_MOBILENET_LEVEL_ENDS = (2, 4, 9, 13)


class PretrainedWeightsError(ConfigError):
    """``pretrained_path`` is missing, unreadable or does not fit the trunk, or the ImageNet weights of
    ``pretrained: imagenet`` cannot be fetched (a ValueError, printed by the CLI as one line)."""


def load_trunk_weights(trunk: nn.Module, path: str | os.PathLike) -> None:
    """Load a torchvision state dict (e.g. ``resnet50-11ad3fa6.pth``) into ``trunk``.

    The classifier (``fc.*``, ``classifier.*``) is ignored; any other missing or extra key is an error naming the
    file. Nothing is ever downloaded."""
    state = load_weights_file(path, "pretrained_path", PretrainedWeightsError)
    load_trunk_state(trunk, state, f"pretrained_path {path}")


def imagenet_state_dict(trunk_name: str) -> dict[str, torch.Tensor]:
    """torchvision's ImageNet weights of ``trunk_name`` (``IMAGENET1K_V1``, the weights of the paper's
    era) through its weights API: read from the torch cache (``$TORCH_HOME/hub/checkpoints``),
    downloaded there on first use."""
    weights = torchvision.models.get_model_weights(trunk_name)["IMAGENET1K_V1"]
    try:
        return weights.get_state_dict(progress=True, check_hash=True)
    except (OSError, RuntimeError) as error:  # no network, a truncated file, ...
        raise PretrainedWeightsError(
            f"model.pretrained=imagenet: cannot fetch {weights.url} ({error}); download it once and set "
            "model.pretrained_path to the file"
        ) from error


def load_trunk_state(trunk: nn.Module, state, source: str) -> None:
    """Load a torchvision state dict ``state`` (possibly wrapped in ``state_dict`` / ``model``, keys
    possibly prefixed ``module.``) into ``trunk``, ignoring the classifier; ``source`` names it in errors."""
    for wrapper in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(wrapper), dict):
            state = state[wrapper]
    if not isinstance(state, dict):
        raise PretrainedWeightsError(f"{source}: expected a state dict, got {type(state).__name__}")
    heads = ("fc.", "classifier.")
    state = {k.removeprefix("module."): v for k, v in state.items() if not k.removeprefix("module.").startswith(heads)}
    try:
        result = trunk.load_state_dict(state, strict=False)
    except RuntimeError as error:  # tensor shapes differ: weights of another trunk
        raise PretrainedWeightsError(f"{source}: does not fit the trunk: {error}") from error
    missing = [k for k in result.missing_keys if not k.startswith(heads)]
    if missing or result.unexpected_keys:
        raise PretrainedWeightsError(
            f"{source}: does not fit the trunk (missing {missing[:3]}..., unexpected {result.unexpected_keys[:3]}...)"
        )


class TrunkFPNEncoder(nn.Module):
    """Images ``B x 3 x H x W`` (ImageNet-normalised) -> features ``B x 4*fpn_channels x H/s x W/s``
    (``s`` = feature_stride): torchvision trunk levels at strides 4..32 -> FPN -> each level
    resampled to stride s (area average when finer, bilinear when coarser) -> concatenated."""

    def __init__(self, trunk_name: str, fpn_channels: int, feature_stride: int, pretrained_path: str | None = None,
                 pretrained: str | None = None):
        super().__init__()
        constructor, in_channels = _TRUNKS[trunk_name]
        self.trunk = constructor(weights=None)
        if pretrained_path:  # a local file wins: nothing is downloaded
            load_trunk_weights(self.trunk, pretrained_path)
        elif pretrained == "imagenet":
            load_trunk_state(self.trunk, imagenet_state_dict(trunk_name), "model.pretrained=imagenet")
        # classification heads: unused
        if trunk_name.startswith("resnet"):
            del self.trunk.fc, self.trunk.avgpool
        else:
            del self.trunk.classifier, self.trunk.avgpool
        self.fpn = FeaturePyramidNetwork(list(in_channels), fpn_channels)
        self.feature_stride = feature_stride
        self.out_channels = 4 * fpn_channels

    def levels(self, images: torch.Tensor) -> "collections.OrderedDict[str, torch.Tensor]":
        """The trunk's stride-4, 8, 16, 32 feature maps."""
        t, levels = self.trunk, collections.OrderedDict()
        if hasattr(t, "layer1"):
            x = t.maxpool(t.relu(t.bn1(t.conv1(images))))
            for name in ("layer1", "layer2", "layer3", "layer4"):
                x = levels[name] = getattr(t, name)(x)
        else:
            x, start = images, 0
            for level, end in enumerate(_MOBILENET_LEVEL_ENDS):
                x = levels[str(level)] = t.features[start:end](x)
                start = end
        return levels

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        size = (images.shape[-2] // self.feature_stride, images.shape[-1] // self.feature_stride)
        resampled = []
        for feature, stride in zip(self.fpn(self.levels(images)).values(), (4, 8, 16, 32)):
            if stride < self.feature_stride:
                feature = F.adaptive_avg_pool2d(feature, size)
            elif stride > self.feature_stride or feature.shape[-2:] != size:
                feature = F.interpolate(feature, size=size, mode="bilinear", align_corners=False)
            resampled.append(feature)
        return torch.cat(resampled, dim=1)


def _register(trunk_name: str) -> None:
    @IMAGE_ENCODERS.register(f"{trunk_name}_fpn")
    def build(cfg: ModelConfig) -> TrunkFPNEncoder:
        return TrunkFPNEncoder(trunk_name, cfg.fpn_channels, cfg.feature_stride, cfg.pretrained_path, cfg.pretrained)


for _name in _TRUNKS:
    _register(_name)


def build_image_encoder(cfg: ModelConfig) -> nn.Module:
    """The image encoder named by ``cfg.image_encoder`` (ValueError naming the choices if unknown)."""
    return IMAGE_ENCODERS.get(cfg.image_encoder)(cfg)
