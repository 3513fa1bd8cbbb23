"""FiLM Q-Former and the offline text encoders."""

import os

import pytest
import torch

from encoders.diffuview.qformer import FiLMQFormer, sincos_2d
from encoders.diffuview.text import HashTextEncoder, MiniLMTextEncoder, make_text_encoder

torch.set_num_threads(1)
FEATS = [torch.randn(2, 64, 4, 4), torch.randn(2, 32, 8, 8)]


def _qformer(use_film=True):
    torch.manual_seed(0)
    return FiLMQFormer(
        [64, 32], num_queries=8, dim=32, num_layers=2, num_heads=4, text_dim=16, use_film=use_film
    )


def test_qformer_shapes_and_film_effect():
    text = HashTextEncoder(dim=16)
    a = text.encode(["open the door", "open the door"])
    b = text.encode(["hammer the nail", "hammer the nail"])
    qf = _qformer()
    ta, tb = qf(FEATS, a), qf(FEATS, b)
    assert ta.shape == (2, 8, 32)
    assert (ta - tb).abs().max() > 1e-3  # the instruction modulates the tokens
    plain = _qformer(use_film=False)
    torch.testing.assert_close(plain(FEATS, a), plain(FEATS, b))
    torch.testing.assert_close(plain(FEATS, None), plain(FEATS, a))
    # the tokens depend on the visual features
    assert (qf([f + 1.0 for f in FEATS], a) - ta).abs().max() > 1e-3
    with pytest.raises(ValueError):
        qf(FEATS, None)
    with pytest.raises(ValueError):
        qf(FEATS[:1], a)


def test_sincos_positions_distinct_and_bounded():
    pos = sincos_2d(4, 6, 32)
    assert pos.shape == (24, 32) and pos.abs().max() <= 1.0
    assert torch.cdist(pos, pos).fill_diagonal_(1.0).min() > 1e-3


def test_hash_encoder_deterministic_and_explicit_only():
    enc = make_text_encoder("hash", dim=8)
    torch.testing.assert_close(enc.encode(["x"]), HashTextEncoder(8).encode("x"))
    assert not torch.allclose(enc.encode("x"), enc.encode("y"))
    with pytest.raises(ValueError):
        make_text_encoder("clip")  # no CLIP weights here: unknown, never a fallback
    with pytest.raises(ValueError):
        make_text_encoder("bert")


def test_minilm_loads_offline_and_caches():
    os.environ["HF_HUB_OFFLINE"] = "1"
    enc = MiniLMTextEncoder()
    assert enc.dim == 384
    emb = enc.encode(["open the door", "hammer the nail", "open the door"])
    assert emb.shape == (3, 384)
    torch.testing.assert_close(emb[0], emb[2])
    torch.testing.assert_close(emb.norm(dim=-1), torch.ones(3))
    assert len(enc._cache) == 2
    door2 = enc.encode("open a door")[0]
    assert door2 @ emb[0] > door2 @ emb[1]  # real semantics, unlike the hash fallback
