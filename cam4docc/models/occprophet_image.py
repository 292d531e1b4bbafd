"""OccProphet's image trunk (github JLChen-C/OccProphet, ``CustomResNet`` of its configs): ResNet-34
whose basic blocks in stages 2-4 have a deformable 3 x 3 second conv (DCN v1, one offset group)
and a global-context block (GCNet, channel-add fusion, ratio 1/4) after it, a frozen stem
(mmdet's ``frozen_stages=0``), then SECOND's FPN (``SecondFPNNeck``, shared with the reference's
OCFNet) to 4 x 128 channels at stride 16. Parameter names are mmdet's (``conv2.conv_offset``,
``context_block.*``) so its checkpoints load by prefix alone."""

from __future__ import annotations

import torch
import torchvision
from torch import nn
from torchvision.ops import deform_conv2d

from cam4docc.models.config import ModelConfig
from cam4docc.models.image_encoder import PretrainedWeightsError, imagenet_state_dict, load_trunk_state
from cam4docc.models.reference_image import ResNetTrunkSecondFPN, SecondFPNNeck
from cam4docc.models.registry import IMAGE_ENCODERS
from cam4docc.models.weights_file import load_weights_file

#: Stages (layer1..layer4) whose blocks get the deformable conv and the context block (its configs).
DEFORMABLE_STAGES = (False, True, True, True)
CONTEXT_RATIO = 0.25


class DeformableConv2d(nn.Module):
    """mmcv's ``DCN`` (``DeformConv2dPack``) as a 3 x 3, stride-1 conv without bias: ``conv_offset``
    (zero-initialised, with bias) predicts (dy, dx) per kernel tap, then
    ``torchvision.ops.deform_conv2d``. ``B x C x h x w`` -> ``B x out x h x w``."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int = 3):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel, kernel))
        nn.init.kaiming_uniform_(self.weight, nonlinearity="relu")
        self.conv_offset = nn.Conv2d(in_channels, 2 * kernel * kernel, kernel, padding=kernel // 2)
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)
        self.padding = kernel // 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return deform_conv2d(x, self.conv_offset(x), self.weight, padding=self.padding)


class ContextBlock(nn.Module):
    """GCNet's global context block (attention pooling, channel-add fusion): a softmax over the
    ``h x w`` cells of a 1 x 1 conv gives one context vector per image, which a bottleneck
    (1 x 1 conv to ``ratio`` C, LayerNorm, ReLU, 1 x 1 conv back; the last zero-initialised) turns
    into a per-channel offset added everywhere. ``B x C x h x w`` -> the same."""

    def __init__(self, channels: int, ratio: float = CONTEXT_RATIO):
        super().__init__()
        planes = int(channels * ratio)
        self.conv_mask = nn.Conv2d(channels, 1, 1)
        nn.init.kaiming_normal_(self.conv_mask.weight, mode="fan_in", nonlinearity="relu")
        nn.init.zeros_(self.conv_mask.bias)
        self.channel_add_conv = nn.Sequential(nn.Conv2d(channels, planes, 1), nn.LayerNorm([planes, 1, 1]),
                                              nn.ReLU(inplace=True), nn.Conv2d(planes, channels, 1))
        nn.init.zeros_(self.channel_add_conv[-1].weight)
        nn.init.zeros_(self.channel_add_conv[-1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c = x.shape[:2]
        attention = self.conv_mask(x).view(b, 1, -1).softmax(dim=-1)  # B x 1 x hw
        context = (x.view(b, c, -1) * attention).sum(-1).view(b, c, 1, 1)
        return x + self.channel_add_conv(context)


class DeformableContextBlock(nn.Module):
    """A ResNet basic block with ``DeformableConv2d`` as its second conv and a ``ContextBlock``
    after that conv's BatchNorm (before the shortcut sum), as mmdet's block with ``dcn`` and an
    ``after_conv2`` plugin; built from torchvision's block (its conv1, bn1, bn2, downsample)."""

    def __init__(self, block: torchvision.models.resnet.BasicBlock):
        super().__init__()
        planes = block.conv2.out_channels
        self.conv1, self.bn1, self.relu, self.bn2 = block.conv1, block.bn1, block.relu, block.bn2
        self.conv2 = DeformableConv2d(planes, planes)
        self.context_block = ContextBlock(planes)
        self.downsample = block.downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.context_block(self.bn2(self.conv2(out)))
        identity = x if self.downsample is None else self.downsample(x)
        return self.relu(out + identity)


class DeformableResNetSecondFPN(ResNetTrunkSecondFPN):
    """Images ``B x 3 x H x W`` (ImageNet-normalised) -> ``B x 4 fpn_channels x H/16 x W/16``: the
    trunk above (torchvision's ResNet-34, stages 2-4 rebuilt as ``DeformableContextBlock``s) ->
    ``SecondFPNNeck`` on its four levels (64, 128, 256, 512 channels). ImageNet weights
    (``pretrained_path`` / ``pretrained: imagenet``) fill the plain parts; the offsets and context
    blocks start at their init (zero offsets, zero context: the pretrained network at step 0)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.trunk = torchvision.models.resnet34(weights=None)
        state = None
        if cfg.pretrained_path:
            state = load_weights_file(cfg.pretrained_path, "pretrained_path", PretrainedWeightsError)
        elif cfg.pretrained == "imagenet":
            state = imagenet_state_dict("resnet34")
        if state is not None:
            load_trunk_state(self.trunk, state, "model.pretrained_path / pretrained (resnet34)")
        del self.trunk.fc, self.trunk.avgpool
        for stage, deformable in zip((self.trunk.layer1, self.trunk.layer2, self.trunk.layer3, self.trunk.layer4),
                                     DEFORMABLE_STAGES):
            if deformable:
                for i, block in enumerate(stage):
                    stage[i] = self._deformable(block)
        self.neck = SecondFPNNeck((64, 128, 256, 512), cfg.fpn_channels, cfg.feature_stride)
        self._finish(cfg.fpn_channels, cfg.frozen_stem)

    @staticmethod
    def _deformable(block: nn.Module) -> DeformableContextBlock:
        weight = block.conv2.weight.detach().clone()  # the (pretrained) 3 x 3 weight becomes the DCN's
        rebuilt = DeformableContextBlock(block)
        with torch.no_grad():
            rebuilt.conv2.weight.copy_(weight)
        return rebuilt



@IMAGE_ENCODERS.register("resnet34_dcn_gc_secondfpn")
def _resnet34_dcn_gc_secondfpn(cfg: ModelConfig) -> nn.Module:
    return DeformableResNetSecondFPN(cfg)
