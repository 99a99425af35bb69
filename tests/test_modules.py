"""The GMM head."""

import pytest
import torch


def test_a_nonnegative_gmm_head_starts_spread_over_its_range_and_never_goes_below_zero():
    from torchrl_scvar.modules import GMMHead

    head = GMMHead(8, 4, loc_range=(0.0, 8.0), nonnegative_loc=True)
    loc, scale, weight = head(torch.zeros(3, 8))
    torch.testing.assert_close(loc[0], torch.tensor([1.0, 3.0, 5.0, 7.0]))
    with torch.no_grad():
        head.linear.bias[:4] = -50.0
    assert (head(torch.randn(100, 8))[0] >= 0).all()
    with pytest.raises(ValueError, match="low >= 0"):
        GMMHead(8, 4, loc_range=(-1.0, 8.0), nonnegative_loc=True)
