"""Multi-view UNet (2D + 3D attention), conditioning, latent codecs, pretraining objective and the UNet encoder."""

import pytest
import torch

from encoders.diffuview.conditioning import GeometryConditioner
from encoders.diffuview.latent import DiffusersVAELatent, PixelLatent, TinyAutoencoder, train_autoencoder
from encoders.diffuview.multiview_unet import MultiViewUNet, MultiViewUNetConfig
from encoders.diffuview.pretraining import MultiViewDiffusion, psnr
from encoders.diffuview.synthetic import synthetic_multiview_batch
from encoders.diffuview.unet_encoder import DiffuViewUNetEncoder

torch.set_num_threads(1)


def _unet(**kw):
    torch.manual_seed(0)
    cfg = MultiViewUNetConfig(in_channels=3, channels=(16, 32), attention_levels=(True, True), groups=4, **kw)
    return MultiViewUNet(cfg).eval()


def _x(b=2, v=4, seed=0):
    return torch.randn(b, v, 3, 8, 8, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("n,m", [(1, 0), (1, 1), (2, 3), (3, 2), (3, 5)])
def test_unet_any_number_of_sources_and_targets(n, m):
    net = _unet()
    v = n + m
    is_source = torch.arange(v).expand(2, v) < n
    out, feats = net(_x(v=v), torch.tensor([5, 700]), is_source, return_features=True)
    assert out.shape == (2, v, 3, 8, 8)
    assert [tuple(f.shape) for f in feats] == [(2, v, 32, 4, 4), (2, v, 16, 8, 8)]
    assert net.feature_channels == [32, 16]


def test_3d_attention_mixes_views_2d_only_does_not():
    x = _x(v=3)
    is_source = torch.tensor([[True, False, False]] * 2)
    t = torch.tensor([10, 10])
    x2 = x.clone()
    x2[:, 0] += 1.0
    full = _unet()
    delta = (full(x2, t, is_source) - full(x, t, is_source))[:, 1:].abs().max()
    assert delta > 1e-4
    only2d = _unet(use_3d_attention=False)
    torch.testing.assert_close(only2d(x2, t, is_source)[:, 1:], only2d(x, t, is_source)[:, 1:])
    # the source/target flag alone is per-view too
    flag = is_source.clone()
    flag[:, 1] = True
    torch.testing.assert_close(only2d(x, t, flag)[:, 2], only2d(x, t, is_source)[:, 2])


def test_view_permutation_equivariance():
    net = _unet()
    x = _x(v=4)
    is_source = torch.tensor([[True, True, False, False], [True, False, False, False]])
    t = torch.tensor([3, 400])
    perm = torch.tensor([2, 0, 3, 1])
    out = net(x, t, is_source)
    out_p = net(x[:, perm], t, is_source[:, perm])
    torch.testing.assert_close(out_p, out[:, perm], atol=1e-5, rtol=1e-4)


def test_unet_rejects_bad_shapes():
    net = _unet()
    with pytest.raises(ValueError):
        net(torch.randn(1, 2, 3, 7, 8), torch.tensor([1]), torch.ones(1, 2, dtype=torch.bool))
    with pytest.raises(ValueError):
        net(torch.randn(1, 2, 4, 8, 8), torch.tensor([1]), torch.ones(1, 2, dtype=torch.bool))


def test_conditioner_flags():
    torch.manual_seed(0)
    b, v, h, w = 1, 2, 16, 16
    args = (
        torch.rand(b, v, 3, h, w),
        torch.rand(b, v, h, w),
        torch.ones(b, v, h, w),
        torch.randn(b, v, 6, h, w),
    )
    is_source = torch.tensor([[True, False]])
    full = GeometryConditioner(4, hidden=8)
    assert full(*args, is_source, (8, 8)).abs().max() == 0  # zero-initialised output: starts as identity
    torch.nn.init.normal_(full.out.weight)
    assert full(*args, is_source, (8, 8)).shape == (b, v, 4, 8, 8)
    assert GeometryConditioner(4, hidden=8, use_plucker=False).in_channels == 5
    no_warp = GeometryConditioner(4, hidden=8, use_warp=False)
    torch.nn.init.normal_(no_warp.out.weight)
    other = (torch.rand(b, v, 3, h, w),) + args[1:]
    out1, out2 = no_warp(*args, is_source, (8, 8)), no_warp(*other, is_source, (8, 8))
    torch.testing.assert_close(out1[:, 1], out2[:, 1])  # target view ignores its warped image
    assert (out1[:, 0] - out2[:, 0]).abs().max() > 1e-4  # the source view still sees its own image
    assert no_warp(*args, is_source, (5, 5)).shape[-2:] == (5, 5)


def _model(**kw):
    torch.manual_seed(0)
    cfg = MultiViewUNetConfig(channels=(16, 32), attention_levels=(False, True), groups=4)
    return MultiViewDiffusion(PixelLatent(16), cfg, image_size=(16, 16), conditioner_hidden=8, **kw)


def test_pretraining_steps_reduce_loss():
    batch = synthetic_multiview_batch(batch_size=4, num_views=3, height=24, width=24, seed=0)
    model = _model()

    def fixed_loss():
        with torch.no_grad():
            return sum(
                model.loss(batch, torch.Generator().manual_seed(s))["loss_mv_diffusion"] for s in range(3)
            )

    before = fixed_loss()
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    for step in range(25):
        out = model.loss(batch, torch.Generator().manual_seed(100 + step))
        assert 1 <= int(out["num_sources"]) <= 2
        opt.zero_grad()
        out["loss_mv_diffusion"].backward()
        opt.step()
    assert fixed_loss() < 0.8 * before


@pytest.mark.parametrize("n", [1, 2, 3])
def test_sample_and_warp_baseline_shapes(n):
    batch = synthetic_multiview_batch(batch_size=2, num_views=n + 2, height=24, width=24, seed=n)
    batch["rgb"] = (batch["rgb"] * 255).to(torch.uint8)  # uint8 input is accepted
    model = _model().eval()
    src = {k: x[:, :n] for k, x in batch.items()}
    tgt = {k: x[:, n:] for k, x in batch.items()}
    out = model.sample(src, tgt, steps=2, generator=torch.Generator().manual_seed(0))
    assert out.shape == (2, 2, 3, 16, 16) and 0 <= out.min() and out.max() <= 1
    base = model.warp_baseline(src, tgt)
    gt = model.resize_images(tgt["rgb"])
    assert base.shape == gt.shape == out.shape
    assert psnr(base, gt).shape == (2, 2)
    torch.testing.assert_close(psnr(gt, gt), torch.full((2, 2), 100.0))


def test_warp_baseline_beats_mean_colour_on_nearby_views():
    batch = synthetic_multiview_batch(batch_size=2, num_views=2, height=32, width=32, seed=3)
    model = MultiViewDiffusion()  # no resizing
    src = {k: x[:, :1] for k, x in batch.items()}
    tgt = dict(src)  # the source camera itself: warping must reproduce the valid pixels
    base = model.warp_baseline(src, tgt)
    mean = src["rgb"].mean(dim=(1, 3, 4))[:, None, :, None, None].expand_as(base)
    assert (psnr(base, src["rgb"]) > psnr(mean, src["rgb"]) + 5).all()


def test_unet_encoder_single_view_features():
    batch = synthetic_multiview_batch(batch_size=2, num_views=1, height=24, width=24, seed=5)
    one = {k: x[:, 0] for k, x in batch.items()}
    args = (one["rgb"], one["depth"], one["intrinsics"], one["extrinsics"])
    model = _model()
    enc = DiffuViewUNetEncoder(model, timestep=10)
    feats = enc(*args)
    assert [tuple(f.shape) for f in feats] == [(2, 32, 8, 8), (2, 16, 16, 16)]
    assert enc.feature_channels == [32, 16]
    assert not feats[0].requires_grad and not any(p.requires_grad for p in model.parameters())
    torch.testing.assert_close(enc(*args)[0], feats[0])  # deterministic: one pass, no sampling noise
    # the Plücker map is relative to the deployed camera: moving camera and scene rigidly changes nothing
    shift = torch.eye(4)
    shift[:3, 3] = torch.tensor([0.3, -0.2, 0.1])
    torch.testing.assert_close(enc(*args[:3], shift @ args[3])[1], feats[1])
    slot = DiffuViewUNetEncoder(model, timestep=10, use_target_slot=True, target_noise="fixed", levels=[1])
    assert [tuple(f.shape) for f in slot(*args)] == [(2, 16, 16, 16)]
    tuned = DiffuViewUNetEncoder(_model(), freeze=False)
    tuned(*args)[0].sum().backward()
    assert tuned.model.unet.conv_in.weight.grad is not None
    with pytest.raises(ValueError):
        DiffuViewUNetEncoder(model, timestep=5000)


def test_tiny_autoencoder_trains_and_vae_path_errors(tmp_path):
    images = synthetic_multiview_batch(batch_size=4, num_views=2, height=16, width=16, seed=0)["rgb"].flatten(
        0, 1
    )
    ae = TinyAutoencoder(latent_channels=4, hidden=8, downsample=4)
    losses = train_autoencoder(ae, images, steps=40, lr=5e-3, batch_size=8)
    assert sum(losses[-5:]) < 0.7 * sum(losses[:5])
    z = ae.encode(images)
    assert z.shape == (8, 4, 4, 4) and 0.3 < z.std() < 3
    assert ae.decode(z).shape == images.shape
    with pytest.raises(ValueError):
        ae.encode(torch.rand(1, 3, 10, 16))
    # inside the diffusion model the codec is frozen: the diffusion loss must not reshape the latents
    cfg = MultiViewUNetConfig(channels=(16, 32), attention_levels=(False, True), groups=4)
    model = MultiViewDiffusion(ae, cfg, conditioner_hidden=8)
    batch = synthetic_multiview_batch(batch_size=2, num_views=2, height=16, width=16, seed=1)
    ae.zero_grad(set_to_none=True)  # drop the autoencoder's own training gradients
    model.loss(batch)["loss_mv_diffusion"].backward()
    assert all(p.grad is None for p in ae.parameters())
    assert model.unet.conv_in.weight.grad is not None
    with pytest.raises(FileNotFoundError):
        DiffusersVAELatent.from_local_path(tmp_path / "no_vae")


def test_diffusers_vae_from_local_dir(tmp_path):
    from diffusers import AutoencoderKL

    vae = AutoencoderKL(
        block_out_channels=(8, 8),
        down_block_types=("DownEncoderBlock2D",) * 2,
        up_block_types=("UpDecoderBlock2D",) * 2,
        latent_channels=4,
        norm_num_groups=4,
    )
    vae.save_pretrained(tmp_path / "vae")
    codec = DiffusersVAELatent.from_local_path(tmp_path / "vae")
    assert codec.downsample == 2 and codec.latent_channels == 4
    z = codec.encode(torch.rand(1, 3, 16, 16))
    assert z.shape == (1, 4, 8, 8) and codec.decode(z).shape == (1, 3, 16, 16)


def test_loss_module_and_cross_view_eval():
    from tensordict import TensorDict

    from encoders.diffuview.pretraining import MultiViewDiffusionLoss, evaluate_cross_view

    batch = synthetic_multiview_batch(batch_size=2, num_views=3, height=16, width=16, seed=1)
    model = _model()
    td = TensorDict({"obs": TensorDict(batch, [2])}, [2])
    out = MultiViewDiffusionLoss(model, prefix=("obs",))(td)
    assert out["loss_mv_diffusion"].requires_grad and out["loss_mv_diffusion"] > 0
    metrics = evaluate_cross_view(model, batch, num_sources=2, steps=2)
    assert set(metrics) == {"psnr_diffusion", "psnr_warp"} and metrics["psnr_warp"] > 5
    with pytest.raises(ValueError):
        evaluate_cross_view(model, batch, num_sources=3)


def test_observation_encoder_feeds_policy_head():
    from agents.networks.moe_transformer import (
        MoETransformerConfig,
        MoETransformerNoiseNet,
        TokenConditionMoENet,
    )
    from encoders.diffuview.observation import DiffuViewObservationEncoder
    from encoders.diffuview.qformer import FiLMQFormer
    from encoders.diffuview.text import HashTextEncoder

    b, to = 2, 2
    views = synthetic_multiview_batch(
        batch_size=b, num_views=to, height=24, width=24, seed=2
    )  # frames ~ views
    enc = DiffuViewUNetEncoder(_model())
    qf = FiLMQFormer(enc.feature_channels, num_queries=4, dim=32, num_layers=1, text_dim=16)
    text = HashTextEncoder(16).encode(["open the door"])[0]
    encoder = DiffuViewObservationEncoder(enc, qf, n_obs_steps=to, instruction_emb=text, state_dim=None,
                                          max_depth=100.0)
    obs = {
        "pixels": (views["rgb"] * 255).to(torch.uint8).permute(0, 1, 3, 4, 2),
        "depth": views["depth"],
        "intrinsics": views["intrinsics"],
        "extrinsics": views["extrinsics"],
    }
    condition = encoder.encode(obs)
    assert condition["tokens"].shape == (b, to, 4, 32) and condition["instruction"].shape == (b, 16)
    with pytest.raises(ValueError, match="feature channels"):
        DiffuViewObservationEncoder(enc, FiLMQFormer([8], num_queries=4, dim=32, text_dim=16), to, text, None, 1.0)
    net = MoETransformerNoiseNet(MoETransformerConfig.quick(5, width=32, depth=1, obs_dim=32, lang_dim=16))
    eps = TokenConditionMoENet(net)(torch.randn(b, 10, 5), torch.tensor([3, 50]), condition)
    assert eps.shape == (b, 10, 5)


def test_sampler_recovers_targets_with_an_oracle_denoiser():
    """With a denoiser that returns the exact noise for the true target latents, DDIM must land on the targets."""
    batch = synthetic_multiview_batch(batch_size=1, num_views=3, height=16, width=16, seed=4)
    model = _model().eval()
    src = {k: x[:, :1] for k, x in batch.items()}
    tgt = {k: x[:, 1:] for k, x in batch.items()}
    gt = model.resize_images(tgt["rgb"])
    x0 = model.encode_latents(gt)
    alphas = model.noise_scheduler.alphas_cumprod

    class Oracle(torch.nn.Module):
        def forward(self, x, t, is_source):
            ab = alphas[t[0].long()]
            eps = (x[:, 1:] - ab.sqrt() * x0) / (1 - ab).sqrt()
            return torch.cat([torch.zeros_like(x[:, :1]), eps], 1)

    model.unet = Oracle()
    out = model.sample(src, tgt, steps=5, generator=torch.Generator().manual_seed(0))
    assert (psnr(out, gt) > 40).all()
