"""Output heads: the latent head's shape, phi_j reads the token mean, the dream decoder's patch layout."""

from __future__ import annotations

import pytest
import torch

from mindvla.model.heads import DreamDecoder, GeoProjector, LatentHead


def test_latent_head_maps_object_queries_to_the_three_view_latent():
    head = LatentHead(n_queries=3, n_embd=8, latent_shape=(3, 2, 4, 4), hidden=16)
    assert head(torch.randn(5, 7, 3, 8)).shape == (5, 7, 3, 2, 4, 4)


def test_geo_projector_reads_the_mean_of_the_visual_tokens():
    torch.manual_seed(0)
    phi = GeoProjector(n_embd=8, hidden=16, teacher_dim=12)
    tokens = torch.randn(2, 6, 8)
    out = phi(tokens)
    assert out.shape == (2, 12)
    assert torch.allclose(out, phi(tokens[:, torch.randperm(6)]), atol=1e-6)  # order of tokens does not matter
    assert torch.allclose(out, phi(tokens.mean(1, keepdim=True)), atol=1e-6)


def test_dream_decoder_puts_every_patch_where_it_belongs():
    p, side, cams = 4, 2, 2
    dec = DreamDecoder(n_embd=8, n_cams=cams, image_size=p * side, patch=p, width=16, depth=0, n_head=2)
    with torch.no_grad():  # no layers, zero weights: each patch is the out layer's bias, pixel (ch, i, j) = its index
        dec.out.weight.zero_()
        dec.out.bias.copy_(torch.arange(3 * p * p, dtype=torch.float32))
    frames = dec(torch.randn(1, 3, 8))
    assert frames.shape == (1, cams, 3, p * side, p * side)
    for ch in range(3):
        for i in range(p * side):
            for j in range(p * side):
                assert frames[0, 1, ch, i, j] == ch * p * p + (i % p) * p + (j % p)


def test_dream_decoder_refuses_an_image_size_off_the_patch_grid():
    with pytest.raises(ValueError, match="not a multiple of the dream patch size"):
        DreamDecoder(n_embd=8, n_cams=1, image_size=30, patch=4, width=16, depth=0, n_head=2)
