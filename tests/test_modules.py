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


@pytest.mark.parametrize("positive_map", ["softplus", "abs"])
def test_a_gmm_head_starts_at_its_initial_locations_and_scales_under_either_positive_map(positive_map):
    from torchrl_scvar.modules import GMMHead

    head = GMMHead(8, 4, loc_range=(0.0, 8.0), nonnegative_loc=True, positive_map=positive_map, min_scale=1e-3)
    loc, scale, _ = head(torch.zeros(3, 8))
    torch.testing.assert_close(loc[0], torch.tensor([1.0, 3.0, 5.0, 7.0]))
    torch.testing.assert_close(scale[0], torch.full((4,), 4.0))


def test_an_abs_head_keeps_a_gradient_where_softplus_saturates():
    """A component pinned at loc 0 / min_scale (returns of exactly 0) must move when its target does: softplus's
    slope there is ~0, |x|'s is 1."""
    from torchrl_scvar.modules import GMMHead

    slopes = {}
    for positive_map in ("softplus", "abs"):
        head = GMMHead(8, 2, nonnegative_loc=True, positive_map=positive_map)
        with torch.no_grad():
            head.linear.bias[:4] = -30.0 if positive_map == "softplus" else 1e-6  # loc ~0, scale ~min_scale
        loc, scale, _ = head(torch.zeros(1, 8))
        (loc.sum() + scale.sum()).backward()
        slopes[positive_map] = head.linear.bias.grad[:4].abs().min().item()
    assert slopes["softplus"] < 1e-12 and slopes["abs"] == 1.0
    with pytest.raises(ValueError, match="positive_map"):
        GMMHead(8, 2, positive_map="exp")
