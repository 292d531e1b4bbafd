"""Activation checkpointing (``model.checkpointing``, the reference's ``with_cp``): the residual
blocks of the image trunk, the depth net and the 3D parts keep only their inputs in the forward
and recompute their insides in the backward, trading more compute (x1.06-1.25 the CPU time of a
step) for the activation memory of everything inside a block (docs/training.md, "Training memory").

torch's own wrapper does the work (``apply_activation_checkpointing``): its state-dict hooks keep
the parameter names of the state dict unchanged, so checkpoints load with checkpointing on or off
(``named_parameters`` shows the wrapper, ``..._checkpoint_wrapped_module...``, inside a name).
BatchNorm inside a recomputed block updates its running statistics in both forwards, as the
reference's ``with_cp`` (torch's checkpoint) does."""

from __future__ import annotations

import functools

from torch import nn
from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import (
    CheckpointImpl,
    apply_activation_checkpointing,
    checkpoint_wrapper,
)
from torchvision.models.mobilenetv3 import InvertedResidual
from torchvision.models.resnet import BasicBlock, Bottleneck

from cam4docc.models.prediction import ResidualUnit3d
from cam4docc.models.voxel_encoder import BasicBlock3d

#: The blocks recomputed in the backward: torchvision's ResNet and MobileNetV3 blocks (image trunks,
#: depth net) and the 3D residual blocks (voxel encoder, prediction module).
CHECKPOINTED_BLOCKS: tuple[type[nn.Module], ...] = (
    Bottleneck, BasicBlock, InvertedResidual, BasicBlock3d, ResidualUnit3d
)


def checkpoint_blocks(model: nn.Module) -> nn.Module:
    """Wrap every ``CHECKPOINTED_BLOCKS`` module of ``model`` (in place) so that its activations
    are recomputed in the backward pass (non-reentrant checkpointing); returns ``model``."""
    wrapper = functools.partial(checkpoint_wrapper, checkpoint_impl=CheckpointImpl.NO_REENTRANT)
    apply_activation_checkpointing(model, checkpoint_wrapper_fn=wrapper,
                                   check_fn=lambda module: isinstance(module, CHECKPOINTED_BLOCKS))
    return model
