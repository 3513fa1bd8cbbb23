"""Shapes and behaviour of the point-cloud, state, image and composed observation encoders."""

import pytest
import torch
from tensordict import TensorDict

from common.normalizer import MinMaxNormalizer
from encoders.clock import ClockEncoder
from encoders.image import ImageEncoder
from encoders.observation import ObservationEncoder
from encoders.point_cloud import PointCloudEncoder
from encoders.state import StateEncoder

torch.set_num_threads(1)


def test_point_cloud_encoder_pooled_and_per_point():
    enc = PointCloudEncoder(3, 64)
    pts = torch.randn(5, 128, 6)  # xyzrgb into an xyz encoder: colour is ignored
    per_point, pooled = enc.forward_points(pts)
    assert per_point.shape == (5, 128, 256) and pooled.shape == (5, 64)
    assert torch.allclose(enc(pts), pooled)
    assert torch.allclose(enc(pts[..., :3]), pooled)
    # max-pool: invariant to point order
    perm = torch.randperm(128)
    assert torch.allclose(enc(pts[:, perm]), pooled, atol=1e-5)
    with pytest.raises(ValueError, match="point cloud"):
        PointCloudEncoder(6, 64)(torch.randn(2, 10, 3))


def test_sparse_backward_matches_dense():
    torch.manual_seed(0)
    sparse = PointCloudEncoder(3, 16, sparse_backward=True)
    dense = PointCloudEncoder(3, 16, sparse_backward=False)
    dense.load_state_dict(sparse.state_dict())
    pts = torch.randn(2, 3, 200, 3)
    out_s, out_d = sparse(pts), dense(pts)
    assert out_s.shape == (2, 3, 16) and torch.allclose(out_s, out_d, atol=1e-5)
    weights = torch.randn(2, 3, 16)
    (out_s * weights).sum().backward()
    (out_d * weights).sum().backward()
    for (name, ps), pd in zip(sparse.named_parameters(), dense.parameters()):
        assert torch.allclose(ps.grad, pd.grad, atol=1e-4, rtol=1e-4), name


def _one_pass_winners(enc, flat):  # the winner search before chunking: one no-grad pass over all points
    with torch.no_grad():
        return enc.point_mlp(flat).argmax(dim=-2)


def test_chunked_winner_search_gives_the_same_losses_and_gradients(monkeypatch):
    """The chunked, in-place no-grad search picks the very same winners as one pass over all points (ties
    included), so the loss and every gradient are bitwise those of the one-pass version, and equal the dense path
    (autograd through all points) to 1e-6 relative."""
    torch.manual_seed(0)
    enc = PointCloudEncoder(3, 64)
    pts = torch.rand(5, 2, 512, 3)  # 10 clouds: chunks of 4, 4 and a partial 2
    pts[1, 0, 100:140] = pts[1, 0, 200:240]  # duplicated points: ties go to the first one
    pts[3, 1] = 0.5  # all points equal: every channel ties
    flat = pts.reshape(-1, 512, 3)
    assert enc._SEARCH_CHUNK_POINTS // 512 < flat.shape[0]
    assert torch.equal(enc._winners(flat), _one_pass_winners(enc, flat))

    weights = torch.randn(5, 2, 64)

    def run(mode):
        enc.zero_grad()
        if mode == "dense":
            enc.sparse_backward = False
        with monkeypatch.context() as m:
            if mode == "one_pass":
                m.setattr(enc, "_winners", lambda f: _one_pass_winners(enc, f))
            out = enc(pts)
        enc.sparse_backward = True
        loss = (out * weights).sum()
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in enc.parameters()]

    (loss_new, grads_new), (loss_old, grads_old) = run("chunked"), run("one_pass")
    loss_dense, grads_dense = run("dense")
    assert torch.equal(loss_new, loss_old)
    assert all(torch.equal(a, b) for a, b in zip(grads_new, grads_old))
    torch.testing.assert_close(loss_new, loss_dense, rtol=1e-6, atol=1e-6)
    for (name, _), a, b in zip(enc.named_parameters(), grads_new, grads_dense):  # sums over other point sets:
        assert (a - b).abs().max() <= 1e-6 * b.abs().max(), name                 # equal to 1e-6 of the scale


def test_state_encoder():
    enc = StateEncoder(24, (64, 64))
    assert enc(torch.randn(3, 2, 24)).shape == (3, 2, 64)
    with pytest.raises(ValueError, match="state"):
        enc(torch.randn(3, 23))


def test_clock_encoder_separates_nearby_steps():
    enc = ClockEncoder(num_frequencies=6, out_dim=8)
    out = enc(torch.tensor([[0.0], [0.5], [1.0]]))
    assert out.shape == (3, 8) and not torch.allclose(out[0], out[1])

    def feats(t):
        return torch.cat([t, (t * enc.freqs).sin(), (t * enc.freqs).cos()], -1)

    # steps 45 and 50 of 200 differ by 0.025 in t but by far more in the fastest Fourier features
    assert (feats(torch.tensor([0.225])) - feats(torch.tensor([0.25]))).abs().max() > 0.5
    with pytest.raises(ValueError, match="progress"):
        enc(torch.rand(3, 2))


def test_image_encoder_crop_train_random_eval_centre():
    torch.manual_seed(0)
    enc = ImageEncoder(crop_shape=(28, 28), out_dim=16, pool="avg")
    imgs = torch.randint(0, 256, (2, 3, 32, 32, 3), dtype=torch.uint8)  # [B, V, H, W, 3]
    assert enc(imgs).shape == (2, 3, 16)
    x = torch.arange(2 * 3 * 32 * 32, dtype=torch.float32).reshape(2, 3, 32, 32)
    enc.eval()
    centre = enc.crop(x)
    assert torch.equal(centre, x[:, :, 2:30, 2:30])
    enc.train()
    crops = torch.stack([enc.crop(x) for _ in range(20)])
    assert crops.shape[1:] == (2, 3, 28, 28)
    assert not all(torch.equal(c, crops[0]) for c in crops)  # random offsets in training
    c = crops[0, 0, 0]  # each crop is a contiguous window of its image
    top, left = divmod(int(c[0, 0].item()), 32)
    assert torch.equal(c, x[0, 0, top: top + 28, left: left + 28])
    enc.eval()
    assert torch.allclose(enc(imgs), enc(imgs))


def _obs_encoder(**kw):
    norm = MinMaxNormalizer({"agent_pos": 4})
    encoders = {"point_cloud": PointCloudEncoder(3, 8), "agent_pos": StateEncoder(4, (16, 16))}
    return ObservationEncoder(encoders, {"point_cloud": (32, 6), "agent_pos": (4,)}, n_obs_steps=2,
                              normalizer=norm, **kw)


def test_observation_encoder_condition_layout():
    enc = _obs_encoder()
    assert enc.frame_dim == 24 and enc.out_dim == 48
    td = TensorDict({("obs", "point_cloud"): torch.randn(3, 2, 32, 6), ("obs", "agent_pos"): torch.randn(3, 2, 4)},
                    [3])
    enc(td)
    cond = td["condition"]
    assert cond.shape == (3, 48)
    # oldest frame first, keys in order: [pc_0, state_0, pc_1, state_1]
    pc1 = enc.encoders["point_cloud"](td["obs", "point_cloud"][:, 1])
    assert torch.allclose(cond[:, 24:32], pc1, atol=1e-6)
    assert enc.in_keys == [("obs", "point_cloud"), ("obs", "agent_pos")]
    assert enc.out_keys == ["condition"]


def test_observation_encoder_bad_shape_is_clear():
    enc = _obs_encoder()
    td = TensorDict({("obs", "point_cloud"): torch.randn(3, 1, 32, 6), ("obs", "agent_pos"): torch.randn(3, 2, 4)},
                    [3])
    with pytest.raises(ValueError, match="point_cloud"):
        enc(td)
    with pytest.raises(KeyError):
        ObservationEncoder({"rgb": StateEncoder(3)}, {"agent_pos": (3,)}, 2)
