"""The Lovasz-softmax occupancy term (``model.loss.lovasz_weight``, ``cam4docc.models.losses.lovasz_softmax``):
exact at hard predictions, against a slow reference of the Lovasz extension, differentiable, blind to
label 255, finite on frames without GMO, and off by default."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from cam4docc.models.config import ConfigError, LossConfig
from cam4docc.models.losses import OCFNetLoss, lovasz_softmax

DEPTH_BINS = (2.0, 6.0, 1.0)
#: Float32 sums of a few hundred terms agree with float64 to about 1e-6: a 1e-5 margin holds anywhere.
TOLERANCE = 1e-5


def hard_logits(pred: torch.Tensor, classes: int, scale: float = 40.0) -> torch.Tensor:
    """Class ids ``B x T x X x Y x Z`` -> logits ``B x T x C x ...`` whose softmax is 1 on that class
    within float32 (exp(-40) ~ 4e-18)."""
    return F.one_hot(pred, classes).movedim(-1, 2).float() * scale


def reference_lovasz(logits: torch.Tensor, labels: torch.Tensor, ignore: int = 255) -> torch.Tensor:
    """Slow Lovasz-softmax from its definition, in float64: per frame, the labelled voxels of all
    samples; per present class, errors sorted descending, sum_i e_i (D(S_i) - D(S_{i-1})) with
    D(S) = |S| / |G u S| (1 - IoU when S is the mispredicted set, G the class's voxels), by sets."""
    probabilities = F.softmax(logits.double(), dim=2)
    values = []
    for t in range(logits.shape[1]):
        voxels = [(b, idx) for b in range(labels.shape[0])
                  for idx in torch.nonzero(labels[b, t] != ignore).tolist()]
        per_class = []
        for c in range(logits.shape[2]):
            truth = {i for i, (b, idx) in enumerate(voxels) if int(labels[b, t][tuple(idx)]) == c}
            if not truth:
                continue
            errors = [abs((1.0 if i in truth else 0.0) - float(probabilities[b, t, c][tuple(idx)]))
                      for i, (b, idx) in enumerate(voxels)]
            order = sorted(range(len(voxels)), key=lambda i: -errors[i])
            chosen: set[int] = set()
            previous, value = 0.0, 0.0
            for i in order:
                chosen.add(i)
                current = len(chosen) / len(truth | chosen)
                value += errors[i] * (current - previous)
                previous = current
            per_class.append(value)
        values.append(sum(per_class) / len(per_class) if per_class else 0.0)
    return torch.tensor(values, dtype=torch.float64)


def random_case(seed: int, classes: int = 2, shape=(2, 3, 4, 3, 2), ignore_fraction: float = 0.2):
    generator = torch.Generator().manual_seed(seed)
    labels = torch.randint(0, classes, shape, generator=generator)
    labels[torch.rand(shape, generator=generator) < ignore_fraction] = 255
    logits = torch.randn(shape[:2] + (classes,) + shape[2:], generator=generator) * 2
    return logits, labels


@pytest.mark.parametrize("classes", [2, 3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_the_slow_reference_on_random_inputs(seed, classes):
    logits, labels = random_case(seed, classes)
    ours = lovasz_softmax(logits, labels)
    assert ours.shape == (3,)
    assert torch.allclose(ours.double(), reference_lovasz(logits, labels), atol=TOLERANCE)
    # the float64 path (the side-by-side double checks) agrees to float64 precision
    assert torch.allclose(lovasz_softmax(logits.double(), labels), reference_lovasz(logits, labels), atol=1e-12)


def test_hard_predictions_give_one_minus_iou_and_zero_when_perfect():
    generator = torch.Generator().manual_seed(3)
    labels = torch.randint(0, 2, (2, 2, 5, 4, 3), generator=generator)
    labels[0, 0, :2] = 255
    pred = torch.randint(0, 2, labels.shape, generator=generator)
    value = lovasz_softmax(hard_logits(pred, 2), labels)
    valid = labels != 255
    for t in range(2):
        misses = []
        for c in range(2):
            predicted, truth = (pred[:, t] == c) & valid[:, t], labels[:, t] == c
            misses.append(1 - float((predicted & truth).sum()) / float((predicted | truth).sum()))
        assert abs(float(value[t]) - sum(misses) / 2) < TOLERANCE
    perfect = lovasz_softmax(hard_logits(labels.clamp(max=1), 2), labels)
    assert float(perfect.abs().max()) < TOLERANCE
    assert float(value.min()) > 0.1  # random guesses are far from perfect


def test_ignored_voxels_change_nothing_and_get_no_gradient():
    logits, labels = random_case(4)
    logits.requires_grad_(True)
    value = lovasz_softmax(logits, labels)
    value.sum().backward()
    ignored = (labels == 255)[:, :, None].expand_as(logits)
    assert ignored.any() and float(logits.grad[ignored].abs().max()) == 0.0
    assert float(logits.grad[~ignored].abs().sum()) > 0
    changed = torch.where(ignored, torch.randn_like(logits) * 10, logits.detach())
    assert torch.allclose(lovasz_softmax(changed, labels), value.detach(), atol=1e-7)


def test_differentiable_and_a_gradient_step_lowers_it():
    logits, labels = random_case(5)
    double = logits.double().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: lovasz_softmax(x, labels), (double,), eps=1e-6, atol=1e-5)
    x = logits.clone().requires_grad_(True)
    before = lovasz_softmax(x, labels).sum()
    before.backward()
    after = lovasz_softmax(x.detach() - 0.5 * x.grad, labels).sum()
    assert float(after) < float(before.detach()) - 1e-3


def test_frames_without_gmo_or_without_labels_are_finite():
    logits, labels = random_case(6)
    labels[:, 0][labels[:, 0] == 1] = 0  # frame 0: free only
    labels[:, 1] = 255  # frame 1: nothing labelled
    logits.requires_grad_(True)
    value = lovasz_softmax(logits, labels)
    value.sum().backward()
    assert torch.isfinite(value).all() and torch.isfinite(logits.grad).all()
    assert float(value[1].detach()) == 0.0
    assert torch.allclose(value.double(), reference_lovasz(logits.detach(), labels), atol=TOLERANCE)
    assert float(value[0].detach()) > 0  # the free class alone still scores the GMO false positives


def test_ocfnet_loss_adds_it_only_when_weighted():
    logits, labels = random_case(7)
    outputs = {"occupancy_logits": logits}
    batch = {"labels": labels}
    off = OCFNetLoss(LossConfig(depth_weight=0.0, flow_weight=0.0), DEPTH_BINS)(outputs, batch)
    assert "lovasz" not in off  # the default: the paper's Eq. 4 unchanged
    on = OCFNetLoss(LossConfig(depth_weight=0.0, flow_weight=0.0, lovasz_weight=0.5), DEPTH_BINS)(outputs, batch)
    expected = lovasz_softmax(logits, labels).mean()
    assert torch.allclose(on["lovasz"], expected)
    assert torch.allclose(on["total"], off["total"] + 0.5 * expected, atol=1e-6)
    with pytest.raises(ConfigError, match="lovasz_weight"):
        LossConfig(lovasz_weight=-1.0)


def test_present_frames_score_t0_only():
    logits, labels = random_case(8)
    outputs, batch = {"occupancy_logits": logits}, {"labels": labels}
    off = OCFNetLoss(LossConfig(depth_weight=0.0, flow_weight=0.0), DEPTH_BINS)(outputs, batch)
    cfg = LossConfig(depth_weight=0.0, flow_weight=0.0, lovasz_weight=0.1, lovasz_frames="present")
    on = OCFNetLoss(cfg, DEPTH_BINS)(outputs, batch)
    expected = lovasz_softmax(logits[:, :1], labels[:, :1])[0]
    assert torch.allclose(on["lovasz"], expected) and torch.allclose(on["total"], off["total"] + 0.1 * expected)
    # the later frames' logits no longer reach the term
    changed = logits.clone()
    changed[:, 1:] = torch.randn_like(changed[:, 1:]) * 5
    assert torch.allclose(OCFNetLoss(cfg, DEPTH_BINS)({"occupancy_logits": changed}, batch)["lovasz"], expected)
    with pytest.raises(ConfigError, match="lovasz_frames"):
        LossConfig(lovasz_frames="future")
