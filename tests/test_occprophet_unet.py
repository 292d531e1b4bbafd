"""OccProphet's UNet on grids that are not multiples of 2^levels (no mirror needed; its equality
with OccProphet's own ``UNetPredictor`` is in test_occprophet_reference.py)."""

import pytest
import torch

from cam4docc.models.occprophet_voxel import OccProphetUNet, padded_size


def test_padded_size_rounds_up_to_the_next_multiple():
    assert [padded_size(n, 8) for n in (1, 4, 5, 8, 9, 16, 50, 64)] == [8, 8, 8, 8, 16, 16, 56, 64]


@pytest.mark.parametrize("levels, grid", [(3, (50, 50, 4)), (3, (64, 64, 5)), (2, (50, 50, 4)), (1, (7, 9, 3))])
def test_unet_keeps_the_grid(levels, grid):
    """The Occ3D camera track's 50 x 50 x 4 grid at three levels: mmdet's rounding took 50 to 48,
    cropped the volume and failed in the output reshape."""
    torch.manual_seed(0)
    unet = OccProphetUNet(in_channels=6, channels=8, frames=2, levels=levels, window=3, channels_per_head=8).eval()
    voxels = torch.randn(1, 2, 6, *grid)
    out = unet(voxels)
    assert out.shape == (1, 2, 8, *grid)
    assert torch.isfinite(out).all()
