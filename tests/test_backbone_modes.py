"""The backbone-comparison rows (issue 15, point 4): noised own latents in one call without VACE
context ("Pretrained T2V"), a random-init transformer with the pretrained VAE, DINOv3 refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.settings import problems
from vidihand.backbone import (
    DINOV3_MISSING,
    TINY_BACKBONE,
    build_backbone,
    extract_features,
    extraction_provenance,
    make_scheduler,
    prompt_embeddings,
    vace_forward,
)

TAPS = ["L3_s1", "L5_s2"]
SAMPLER = {"num_steps": 4, "shift": 5.0, "guidance_scale": 1.0, "base_seed": 0, "conditioning_scale": 1.0}


@pytest.fixture(scope="module")
def clip():
    return np.random.default_rng(0).integers(0, 256, (5, 32, 48, 3), dtype=np.uint8)


def test_noised_latents_is_one_call_on_the_clips_own_latents_without_vace(clip):
    t2v = build_backbone(TINY_BACKBONE | {"extraction": "noised_latents"})
    prompt = prompt_embeddings(TINY_BACKBONE, t2v)
    feats = extract_features(t2v, clip, "toy/s/000000", prompt, TAPS, sampler=SAMPLER)
    # By hand: x_sigma = (1 - sigma) x0 + sigma eps at the tap step's sigma, one call, hints off.
    x0 = t2v.encode_latents(clip)
    eps = t2v.initial_noise("toy/s/000000", 5, 32, 48)
    scheduler = make_scheduler(4, 5.0)
    for name, layer, step in (("L3_s1", 3, 1), ("L5_s2", 5, 2)):
        sigma = float(scheduler.sigmas[step])
        x = (1 - sigma) * x0 + sigma * eps
        cfg = t2v.transformer.config
        with torch.no_grad():
            want = vace_forward(
                t2v.transformer,
                x,
                scheduler.timesteps[step].expand(1),
                prompt,
                torch.zeros((1, cfg.vace_in_channels) + tuple(x0.shape[2:])),
                conditioning_scale=torch.zeros(len(cfg.vace_layers)),
                capture_layers=[layer],
                stop_after_layer=layer,
            ).residuals[layer][0]
        torch.testing.assert_close(feats[name], want)
    # No VACE context: the VACE branch does not matter (it does for ViDiHand's sampling pass).
    with torch.no_grad():
        for block in t2v.transformer.vace_blocks:
            for p in block.parameters():
                p.add_(0.5)
    again = extract_features(t2v, clip, "toy/s/000000", prompt, TAPS, sampler=SAMPLER)
    assert all(torch.equal(again[k], feats[k]) for k in TAPS)
    vace = build_backbone(TINY_BACKBONE)
    sampled = extract_features(vace, clip, "toy/s/000000", prompt, TAPS, sampler=SAMPLER)
    assert (sampled["L3_s1"] - feats["L3_s1"]).abs().max() > 1e-3
    assert extraction_provenance(TINY_BACKBONE | {"extraction": "noised_latents"}) == {"extraction": "noised_latents"}
    assert extraction_provenance(TINY_BACKBONE) == {}


def test_random_init_keeps_the_architecture_and_the_pretrained_vae():
    base = build_backbone(TINY_BACKBONE)
    fresh = build_backbone(TINY_BACKBONE | {"random_init": True, "random_seed": 3})
    same = build_backbone(TINY_BACKBONE | {"random_init": True, "random_seed": 3})
    a, b = base.transformer.state_dict(), fresh.transformer.state_dict()
    assert a.keys() == b.keys() and all(a[k].shape == b[k].shape for k in a)  # same architecture
    assert sum(not torch.equal(a[k], b[k]) for k in a) > len(a) // 2  # fresh weights
    assert all(torch.equal(v, same.transformer.state_dict()[k]) for k, v in b.items())  # seeded
    va, vb = base.vae.state_dict(), fresh.vae.state_dict()
    assert all(torch.equal(va[k], vb[k]) for k in va)  # the VAE stays pretrained
    assert fresh.identity()["random_init"] is True and fresh.weights_hash() != base.weights_hash()
    assert extraction_provenance(TINY_BACKBONE | {"random_init": True}) == {"random_init": {"seed": 0}}


def test_dinov3_and_unknown_modes_are_refused_naming_what_is_missing():
    with pytest.raises(ValueError, match="DINOv3-H\\+ \\(840M\\) image weights"):
        build_backbone({"source": "dinov3"})
    found = problems({"backbone": {"source": "dinov3"}})
    assert len(found) == 1 and DINOV3_MISSING in found[0]
    (bad,) = problems({"backbone": {"source": "tiny", "extraction": "one_step"}})
    assert "backbone.extraction='one_step'" in bad and "noised_latents" in bad
    with pytest.raises(ValueError, match="allowed"):
        build_backbone(TINY_BACKBONE | {"extraction": "one_step"})
