"""The forecast's decision rule: the class each voxel gets from the occupancy logits.

The occupancy cross-entropy weighs class c by ``w_c`` (``model.loss.class_weights``: GMO 5 x), so
the softmax it trains is the posterior of a world where class c is ``w_c`` times as frequent, and
its argmax calls a voxel GMO from a true GMO probability of about 1/6. Logit adjustment (Menon et
al., "Long-tail learning via logit adjustment", ICLR 2021) moves the decision back by subtracting
``tau x log w_c`` from each class's logit before the argmax: ``tau = 0`` is the paper's argmax,
``tau = 1`` the argmax of the unweighted posterior. The loss always sees the raw logits; the rule
applies where a forecast is made (``cam4docc predict`` and the validation IoU of training).
docs/training.md, "The decision rule", measures it."""

from __future__ import annotations

import torch

from cam4docc.models.config import ModelConfig


def decision_logits(logits: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """Occupancy logits ``... x C x X' x Y' x Z'`` (classes 4th from last) -> the scores whose
    argmax is the forecast: ``logits - cfg.logit_adjustment x log(cfg.loss.class_weights[:C])``
    (the logits themselves when the adjustment is 0). Trilinear upsampling commutes with the
    per-class shift, so the scores may be upsampled after it."""
    if cfg.logit_adjustment == 0:
        return logits
    classes = logits.shape[-4]
    weights = torch.tensor(cfg.loss.class_weights[:classes], dtype=logits.dtype, device=logits.device)
    return logits - cfg.logit_adjustment * weights.log().view(classes, 1, 1, 1)
