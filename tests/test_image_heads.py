"""The heads beyond the point-cloud stack: DP reads RGB images, VITA flows between latents. Their data path
(images collected with the demonstrations, refused when absent, rendered in evaluation) and their networks."""


import numpy as np
import pytest
import torch

from bridgepolicy.data.collect import CollectConfig, collect
from bridgepolicy.data.dataset import DatasetError, load_dataset
from bridgepolicy.envs.metaworld import MetaWorldConfig
from bridgepolicy.flow_matching import ot_permutation
from bridgepolicy.networks.images import ResNet, crop
from bridgepolicy.train import load_trained, preset, train

TINY_DP = dict(
    unet=dict(down_dims=[16, 32], step_embed_dim=16),
    image_encoder=dict(widths=[8, 16], blocks=[1, 1], state_out=16),
)
SHORT_EVAL = dict(episodes=2, n_envs=2, env=dict(max_episode_steps=30))


@pytest.fixture(scope="module")
def reach(tmp_path_factory):
    """Two reach demonstrations without images, and the same seeds collected again with 32 x 32 images."""
    root = tmp_path_factory.mktemp("demos")
    env = MetaWorldConfig(task="reach", n_points=64)
    collect(CollectConfig(episodes=2, env=env), root / "clouds.zarr", progress=False)
    collect(CollectConfig(episodes=2, env=MetaWorldConfig(task="reach", n_points=64, rgb_size=(32, 32)),
                          save_image=True), root / "images.zarr", progress=False)
    return root / "clouds.zarr", root / "images.zarr"


def test_images_collected_beside_the_clouds_leave_the_clouds_states_and_actions_unchanged(reach):
    clouds, images = (load_dataset(p) for p in reach)
    assert images.data["img"].shape[1:] == (32, 32, 3) and images.data["img"].dtype == np.uint8
    assert "img" not in clouds.data
    base = ["action", "point_cloud", "state"]
    assert images.fingerprint(base) == clouds.fingerprint(base) == clouds.fingerprint()
    assert images.fingerprint() != clouds.fingerprint()
    assert list(images.attrs["env"]["rgb_size"]) == [32, 32]  # recorded, so evaluation can match it


def test_dp_refuses_a_dataset_without_images_naming_save_image(reach, tmp_path):
    config = preset("cpu", dataset=str(reach[0]), head="dp", steps=2, batch_size=8, out=str(tmp_path), progress=False,
                    policy=TINY_DP)
    with pytest.raises(DatasetError, match=r"clouds\.zarr holds no RGB images \(data/img\).*collect --save-image"):
        train(config)


def test_dp_trains_on_images_and_is_evaluated_on_rendered_images_of_its_size(reach, tmp_path):
    config = preset("cpu", dataset=str(reach[1]), head="dp", steps=3, batch_size=8, out=str(tmp_path), progress=False,
                    warmup_steps=1, checkpoint_every=3, policy=TINY_DP, eval=SHORT_EVAL)
    result = train(config)
    policy = load_trained(tmp_path)
    # the image size came from the data, the crop from it (76/84 of 32, rounded)
    assert policy.config.image_encoder.image_size == (32, 32) and policy.config.image_encoder.crop_size == (29, 29)
    assert "point_cloud" not in policy.normalizer.names
    assert result.final_eval["episodes"] == 2 and np.isfinite(result.history[-1]["loss"])


def test_vita_trains_and_is_evaluated_in_the_simulator(reach, tmp_path):
    config = preset("cpu", dataset=str(reach[0]), head="vita", steps=3, batch_size=8, out=str(tmp_path),
                    progress=False, warmup_steps=1, checkpoint_every=3, eval=SHORT_EVAL,
                    policy=dict(width=16, encoder=dict(point_hidden=[16, 16], point_out=16, state_out=16)))
    result = train(config)
    assert {"loss_flow", "loss_flc", "loss_fld", "loss_ae"} <= set(result.history[-1])
    assert load_trained(tmp_path).unet is None and result.final_eval["episodes"] == 2


def test_the_resnet_is_torchvisions_resnet18_in_size_and_halves_five_times():
    net = ResNet()  # the default: ResNet-18's stages, GroupNorm for BatchNorm (the same parameter count)
    assert sum(p.numel() for p in net.parameters()) == 11_176_512  # torchvision's resnet18 without its fc layer
    x = torch.zeros(2, 3, 76, 76)
    assert net.stages(net.stem(x)).shape == (2, 512, 3, 3)  # 76 -> 38 -> 19 -> 10 -> 5 -> 3
    assert net(x).shape == (2, 512)


def test_random_crops_differ_per_image_and_the_centre_crop_is_centred():
    images = torch.arange(2 * 1 * 6 * 6, dtype=torch.float32).reshape(2, 1, 6, 6).repeat(50, 1, 1, 1)
    centre = crop(images, (4, 4), random=False)
    assert torch.equal(centre, images[:, :, 1:5, 1:5])
    torch.manual_seed(0)
    random = crop(images, (4, 4), random=True)
    corners = {tuple(r[0, 0].tolist()) for r in random[:, :, :1, :1] - images[:, :, :1, :1]}
    assert len(corners) > 1  # windows vary across the batch
    for r, im in zip(random, images):  # each is a 4 x 4 window of its own image
        top, left = divmod(int((r[0, 0, 0] - im[0, 0, 0]).item()), 6)
        assert torch.equal(r, im[:, top : top + 4, left : left + 4])


def test_ot_pairing_finds_the_permutation_of_least_squared_distance():
    g = torch.Generator().manual_seed(0)
    x1 = torch.randn(64, 8, generator=g)
    perm = torch.randperm(64, generator=g)
    x0 = x1[perm] + 0.01 * torch.randn(64, 8, generator=g)  # x0[i] is near x1[perm[i]]
    assert torch.equal(ot_permutation(x0, x1), perm)
    with pytest.raises(ValueError, match=r"same shape \(B, D\)"):
        ot_permutation(x0, x1[:10])


def test_collect_refuses_an_image_size_without_save_image(tmp_path, capsys):
    from bridgepolicy.cli import main

    out = tmp_path / "r.zarr"
    assert main(["collect", "--task", "reach", "--episodes", "1", "--out", str(out), "--image-size", "84", "84"]) == 2
    assert "--image-size sets the size of the stored RGB frames: add --save-image" in capsys.readouterr().err
    assert not out.exists()
