"""upsample_to_grid: chunked == unchunked, and both == one torch trilinear interpolation."""

import pytest
import torch
import torch.nn.functional as F

from cam4docc.models import upsample_to_grid
from cam4docc.models.upsample import _upsample_slab

COARSE, FULL = (8, 6, 3), (32, 24, 12)


def _inputs(seed=0, classes=3):
    generator = torch.Generator().manual_seed(seed)
    logits = torch.randn(2, 5, classes, *COARSE, generator=generator)  # B x T x C x X' x Y' x Z'
    flow = torch.randn(2, 5, 3, *COARSE, generator=generator)
    return logits, flow


@pytest.mark.parametrize("chunk_size", [1, 3, 7, 32, 100])
def test_chunked_equals_unchunked_bit_for_bit(chunk_size):
    logits, flow = _inputs()
    whole = upsample_to_grid(logits, FULL, chunk_size=FULL[0], flow=flow)
    chunked = upsample_to_grid(logits, FULL, chunk_size=chunk_size, flow=flow)
    assert chunked.classes.dtype == torch.uint8 and chunked.classes.shape == (2, 5, *FULL)
    assert chunked.flow.shape == (2, 5, 3, *FULL)
    assert torch.equal(chunked.classes, whole.classes)
    assert torch.equal(chunked.flow, whole.flow)


def test_matches_torch_trilinear_interpolation():
    logits, flow = _inputs(seed=1)
    reference = F.interpolate(logits.flatten(0, 1), size=FULL, mode="trilinear", align_corners=False).view(
        2, 5, 3, *FULL
    )
    slab = _upsample_slab(logits, 0, FULL[0], FULL).movedim(-4, -3)  # ... x C x X x Y x Z
    torch.testing.assert_close(slab, reference, atol=1e-5, rtol=1e-5)
    result = upsample_to_grid(logits, FULL, chunk_size=5, flow=flow)
    top2 = reference.topk(2, dim=2).values
    clear = (top2[:, :, 0] - top2[:, :, 1]) > 1e-4  # argmax is decided (no near-tie)
    assert clear.float().mean() > 0.99  # measured 0.9998-0.9999 (seeds 0-2, 1/2 threads, mkldnn on/off)
    assert torch.equal(result.classes[clear], reference.argmax(dim=2).to(torch.uint8)[clear])
    flow_reference = F.interpolate(flow.flatten(0, 1), size=FULL, mode="trilinear", align_corners=False).view(
        2, 5, 3, *FULL
    )
    torch.testing.assert_close(result.flow, flow_reference, atol=1e-5, rtol=1e-5)


def test_without_flow_and_with_non_integer_factors():
    logits, _ = _inputs(seed=2, classes=2)
    result = upsample_to_grid(logits[0, 0], (13, 7, 5), chunk_size=4)
    assert result.flow is None and result.classes.shape == (13, 7, 5)
    reference = F.interpolate(logits[0, 0][None], size=(13, 7, 5), mode="trilinear", align_corners=False)[0]
    margin = (reference[0] - reference[1]).abs() > 1e-4
    assert torch.equal(result.classes[margin], reference.argmax(0).to(torch.uint8)[margin])


def test_bad_arguments_fail_loudly():
    logits, flow = _inputs()
    with pytest.raises(ValueError, match="chunk_size"):
        upsample_to_grid(logits, FULL, chunk_size=0)
    with pytest.raises(ValueError, match="full_shape"):
        upsample_to_grid(logits, (32, 24), chunk_size=4)
    with pytest.raises(ValueError, match="flow"):
        upsample_to_grid(logits, FULL, chunk_size=4, flow=flow[:, :2])


def test_argmax_classes_equals_torch_argmax_including_ties():
    from cam4docc.models.upsample import argmax_classes

    scores = torch.randint(0, 3, (4, 3, 6, 5)).float()  # many exact ties
    assert torch.equal(argmax_classes(scores, dim=1), scores.argmax(dim=1).to(torch.uint8))
    relative = scores[:, 1:] - scores[:, :1]
    assert torch.equal(argmax_classes(relative, dim=1, implicit_zero=True), scores.argmax(dim=1).to(torch.uint8))
