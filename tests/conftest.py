import pytest
import torch

from bridgepolicy.policies import POLICIES, make_policy

HEADS = list(POLICIES)  # every head, the aligned ones included

# A small stack for fast tests; the shapes of the real ones (9-dim state, 4-dim action, 2 obs steps).
SMALL = dict(
    n_points=64,
    unet=dict(down_dims=[16, 32], step_embed_dim=16),
    encoder=dict(point_hidden=[16, 16], point_out=16, state_out=16),
)


# the image heads' part of it: 16 x 16 images, a 12 x 12 crop, a two-stage ResNet 8/16 wide
SMALL_IMAGE = dict(image_encoder=dict(image_size=[16, 16], crop_size=[12, 12], widths=[8, 16], blocks=[1, 1],
                                      state_out=16))


def make_batch(B=4, To=2, N=64, Ds=9, Da=4, H=8, seed=0, image_size=16):
    """Every observation a head may read (state, cloud, image) and an action chunk."""
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": torch.randn(B, To, Ds, generator=g),
        "observation.point_cloud": torch.randn(B, To, N, 3, generator=g),
        "observation.image": torch.randint(0, 256, (B, To, image_size, image_size, 3), generator=g, dtype=torch.uint8),
        "action": torch.randn(B, H, Da, generator=g),
    }


@pytest.fixture(autouse=True)
def _two_threads():
    torch.set_num_threads(2)


@pytest.fixture
def batch():
    return make_batch()


def small_policy(head, **overrides):
    torch.manual_seed(0)
    extra = SMALL_IMAGE if "observation.image" in POLICIES[head].observation_keys else {}
    p = make_policy(head, **{**SMALL, **extra, **overrides})
    p.fit_normalizer(make_batch(B=32, seed=123))
    return p
