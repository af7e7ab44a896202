"""VACE-branch fine-tuning: trainable set, frozen base, objective, checkpoints, resume — in-process on
the tiny backbone. The finetune stage through the CLI (a kill and its resume, phases on their own
resources, extraction that applies the finished checkpoint and refuses a cache made with another
one) is the e2e scenario tests/e2e/test_finetune_stage.py."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pytest
import torch
from diffusers import WanVACETransformer3DModel
from safetensors.torch import load_file

from cache_schema import latents as lat
from cache_schema.checkpoints import STATE_FILE, VACE_FILE
from vidihand.backbone import (
    TINY_BACKBONE,
    VACE_BRANCH_PREFIXES,
    WAN2_1_VACE_1_3B_TRANSFORMER,
    build_backbone,
    prompt_embeddings,
    vace_branch_parameter_names,
)
from vidihand.backbone.vae import LatentEncoder, load_vae
from vidihand.finetune.loop import parameter_counts, train_vace_phase, trainable_vace_parameters
from vidihand.finetune.objective import loss_weights, training_sigmas
from vidihand.finetune.settings import PhaseSettings
from vidihand.training.checkpoint import latest_checkpoint


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny tensors: one intra-op thread is fastest, and far faster on a shared, loaded machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_trainable_set_is_exactly_the_vace_branch():
    transformer = build_backbone(TINY_BACKBONE).transformer
    params = trainable_vace_parameters(transformer)
    trainable = sorted(n for n, p in transformer.named_parameters() if p.requires_grad)
    assert trainable == vace_branch_parameter_names(transformer)
    assert all(n.startswith(VACE_BRANCH_PREFIXES) for n in trainable)
    assert {"vace_patch_embedding.weight", "vace_blocks.0.proj_in.weight", "vace_blocks.14.proj_out.weight"} <= set(
        trainable
    )
    frozen = [n for n, p in transformer.named_parameters() if not p.requires_grad]
    assert {"patch_embedding.weight", "blocks.0.attn1.to_q.weight", "proj_out.weight", "scale_shift_table"} <= set(
        frozen
    )
    assert sum(p.numel() for p in params) == parameter_counts(transformer)["trainable"] == 224_576
    assert parameter_counts(transformer)["frozen"] == 412_704

    # The real Wan2.1-VACE-1.3B from its config alone (meta device, no weights): its published parameter split.
    with torch.device("meta"):
        real = WanVACETransformer3DModel(**WAN2_1_VACE_1_3B_TRANSFORMER)
    assert parameter_counts(real) == {"trainable": 734_975_232, "frozen": 1_418_996_800}


def test_training_grid_and_wan_loss_weight():
    sigmas = training_sigmas(5.0)
    assert sigmas.shape == (1000,) and sigmas[0] == 1.0 and torch.all(sigmas[1:] < sigmas[:-1])
    s = 1 - 10 / 1000  # entry 10 of linspace(1, 0, 1001)
    assert sigmas[10].item() == pytest.approx(5 * s / (1 + 4 * s), abs=1e-7)
    weights = loss_weights(sigmas, "wan")
    assert weights.mean().item() == pytest.approx(1.0, abs=1e-5)  # normalised over the grid
    assert weights[0].item() == 0.0  # t = 1000: pure noise carries no weight
    # The bell of DiffSynth's Wan trainer (docs/paper_map.md): ≈2.08 at t=500, ≈1.66 at t=702.
    probe = loss_weights(torch.tensor([0.5, 0.702]), "wan")
    assert probe[0].item() == pytest.approx(2.08, abs=0.01) and probe[1].item() == pytest.approx(1.66, abs=0.01)
    assert torch.equal(loss_weights(sigmas, "none"), torch.ones(1000))


def write_latent_cache(root, num_segments=1, seed=0):
    """A real latent cache of tiny random clips (5 frames, 32x48), as the encode stage writes it."""
    rng = np.random.default_rng(seed)
    encoder = LatentEncoder(load_vae(TINY_BACKBONE))
    cache = lat.LatentCache(root)
    grid = lat.grid_name(2, 4, 6)
    cache.create_arrays({grid: num_segments}, ["skeleton", "mesh"])
    rows = []
    for row in range(num_segments):
        clip = rng.integers(0, 256, (5, 32, 48, 3), dtype=np.uint8)
        overlay = clip.copy()
        overlay[:, 8:24, 12:36] = (0.4 * overlay[:, 8:24, 12:36] + 0.6 * np.array([255, 40, 40])).astype(np.uint8)
        cache.write(grid, lat.CONTROL, row, encoder.latents(clip))
        for kind in ("skeleton", "mesh"):
            cache.write(grid, kind, row, encoder.latents(overlay))
        rows.append(
            {
                "segment_id": f"toy/s/{row:06d}",
                "grid": grid,
                "row": row,
                "dataset": "toy",
                "split": "train",
                "kinds": ["skeleton", "mesh"],
            }
        )
    cache.write(grid, lat.INACTIVE, 0, encoder.inactive(5, 32, 48))
    cache.write_index(pa.Table.from_pylist(rows, schema=lat.INDEX_SCHEMA))
    from safetensors.torch import save_file

    save_file(
        {"prompt_embeds": prompt_embeddings(TINY_BACKBONE, build_backbone(TINY_BACKBONE))}, str(root / lat.PROMPT)
    )
    return root


@pytest.fixture(scope="module")
def latents(tmp_path_factory):
    return write_latent_cache(tmp_path_factory.mktemp("latents"))


def settings(**kw):
    base = dict(kind="skeleton", steps=4, lr=1e-3, warmup_steps=1, checkpoint_every=2, log_every=1)
    return PhaseSettings.from_dict(base | kw)


def test_overfit_lowers_the_loss_base_stays_bit_identical_and_checkpoint_round_trips(latents, tmp_path):
    seen = []
    result = train_vace_phase(
        tmp_path / "run",
        TINY_BACKBONE,
        latents,
        settings(steps=25, checkpoint_every=25),
        "cfg",
        wrap_model=lambda m: seen.append(m) or m,
    )
    assert result["step"] == 25
    assert result["probe_end"] < 0.85 * result["probe_start"], result  # one segment, fixed sigmas and noise

    trained, fresh = seen[0].state_dict(), build_backbone(TINY_BACKBONE).transformer.state_dict()
    vace = set(vace_branch_parameter_names(seen[0]))
    assert all(torch.equal(trained[k], fresh[k]) for k in fresh if k not in vace)  # base DiT bit-identical
    assert sum(not torch.equal(trained[k], fresh[k]) for k in vace) >= len(vace) // 2  # the branch moved

    folder = latest_checkpoint(tmp_path / "run")
    saved = load_file(str(folder / VACE_FILE))
    assert sorted(saved) == sorted(vace)  # only the VACE branch is stored
    assert all(torch.equal(saved[k], trained[k]) for k in saved)
    reloaded = build_backbone(TINY_BACKBONE | {"vace_checkpoint": str(folder / VACE_FILE)}).transformer.state_dict()
    assert all(torch.equal(reloaded[k], trained[k]) for k in trained)
    optim = torch.load(folder / "optimizer.pt", weights_only=True)["optimizer"]
    assert len(optim["state"]) == len(vace)  # AdamW moments for the VACE branch only
    assert json.loads((folder / STATE_FILE).read_text())["step"] == 25


def test_resume_continues_the_step_count_and_matches_an_uninterrupted_run(latents, tmp_path):
    whole = train_vace_phase(tmp_path / "whole", TINY_BACKBONE, latents, settings(), "cfg")
    assert whole["step"] == 4

    logged = []
    first = train_vace_phase(
        tmp_path / "cut", TINY_BACKBONE, latents, settings(), "cfg", stop_at=2, log=lambda step, s: logged.append(step)
    )
    assert first["step"] == 2 and first.get("stopped")
    assert json.loads((latest_checkpoint(tmp_path / "cut") / STATE_FILE).read_text())["step"] == 2
    logged.clear()
    second = train_vace_phase(
        tmp_path / "cut", TINY_BACKBONE, latents, settings(), "cfg", log=lambda step, s: logged.append(step)
    )
    assert logged == [3, 4] and second["step"] == 4  # continued at step 3, not from scratch
    a = load_file(str(latest_checkpoint(tmp_path / "whole") / VACE_FILE))
    b = load_file(str(latest_checkpoint(tmp_path / "cut") / VACE_FILE))
    assert all(torch.equal(a[k], b[k]) for k in a)  # same bytes as the run that was never killed
    assert second["probe_start"] == whole["probe_start"]

    with pytest.raises(ValueError, match="another fine-tune config"):
        train_vace_phase(tmp_path / "cut", TINY_BACKBONE, latents, settings(), "other-cfg")


def test_phase_settings_are_checked():
    with pytest.raises(ValueError, match="unknown fine-tune phase settings"):
        PhaseSettings.from_dict({"stepz": 3})
    with pytest.raises(ValueError, match="phase kind"):
        PhaseSettings.from_dict({"kind": "depth"})


def test_bf16_autocast_and_gradient_checkpointing_keep_fp32_master_weights(latents, tmp_path):
    seen = []
    result = train_vace_phase(
        tmp_path / "bf16",
        TINY_BACKBONE,
        latents,
        settings(steps=2),
        "cfg",
        precision="bf16",
        gradient_checkpointing=True,
        wrap_model=lambda m: seen.append(m) or m,
    )
    assert result["step"] == 2 and np.isfinite(result["losses"]["loss"])
    model = seen[0]
    assert model.gradient_checkpointing
    assert {p.dtype for p in model.parameters()} == {torch.float32}  # autocast computes in bf16, Adam updates fp32
    saved = load_file(str(latest_checkpoint(tmp_path / "bf16") / VACE_FILE))
    assert {t.dtype for t in saved.values()} == {torch.float32}
