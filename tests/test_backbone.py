"""Backbone wrapper on the tiny Wan2.1-VACE model: parity with an unmodified diffusers WanVACEPipeline,
early exit, multi-tap passes, deterministic noise, local folders, VACE checkpoints."""

from __future__ import annotations

import copy
import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import PIL.Image
import pytest
import torch
from diffusers import WanVACEPipeline

from vidihand.backbone import (
    TINY_BACKBONE,
    Backbone,
    SamplerSettings,
    Tap,
    build_backbone,
    check_local_folder,
    make_scheduler,
    parse_taps,
    prompt_embeddings,
    read_vace_checkpoint,
    save_vace_checkpoint,
    schedule_provenance,
    segment_noise,
    segment_seed,
    tensors_hash,
    tiny_prompt_embeds,
    vace_branch_parameter_names,
    vace_forward,
)

NUM_FRAMES, HEIGHT, WIDTH = 9, 32, 48  # -> latents [1, 16, 3, 4, 6], patch grid 3 x 2 x 3


@pytest.fixture(scope="module")
def backbone():
    return Backbone.tiny(seed=0)


@pytest.fixture(scope="module")
def frames():
    return np.random.RandomState(7).randint(0, 256, (NUM_FRAMES, HEIGHT, WIDTH, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def prompt(backbone):
    return tiny_prompt_embeds(backbone.text_dim, seed=0)


def make_pipeline(backbone):
    """An unmodified diffusers pipeline around the same modules, scheduler as DESIGN §3."""
    pipe = WanVACEPipeline(
        tokenizer=None,
        text_encoder=None,
        vae=backbone.vae,
        scheduler=make_scheduler(50, 5.0),
        transformer=backbone.transformer,
    )
    pipe.set_progress_bar_config(disable=True)
    return pipe


class PipelineResidualProbe:
    """Forward hooks on an unmodified transformer, recording at one (step, branch) for layers ``layers``:
    the output of blocks[L] (pre-hint), the VACE hint of L (vace_blocks[k] output), the input that the next
    block actually received, and the control tensor the pipeline passed in."""

    def __init__(self, transformer, layers, step, guidance):
        self.step, self.guidance, self.calls, self.record = step, guidance, 0, {}
        vace_layers = list(transformer.config.vace_layers)
        self.handles = [transformer.register_forward_pre_hook(self._on_call, with_kwargs=True)]
        for layer in layers:
            self.handles.append(
                transformer.blocks[layer].register_forward_hook(
                    lambda m, a, out, layer=layer: self._save(("block_out", layer), out)
                )
            )
            if layer + 1 < len(transformer.blocks):
                self.handles.append(
                    transformer.blocks[layer + 1].register_forward_pre_hook(
                        lambda m, a, layer=layer: self._save(("next_in", layer), a[0])
                    )
                )
            if layer in vace_layers:
                k = vace_layers.index(layer)
                self.handles.append(
                    transformer.vace_blocks[k].register_forward_hook(
                        lambda m, a, out, layer=layer: self._save(("hint", layer), out[0])
                    )
                )

    def _on_call(self, module, args, kwargs):
        step, branch = divmod(self.calls, 2) if self.guidance else (self.calls, 0)
        self.active = step == self.step and branch == 0  # cond branch (called first by the pipeline)
        if self.active:
            self.record["control"] = kwargs["control_hidden_states"].detach().clone()
            self.record["timestep"] = kwargs["timestep"].detach().clone()
        self.calls += 1

    def _save(self, key, tensor):
        if self.active:
            self.record[key] = tensor.detach().clone()

    def remove(self):
        for handle in self.handles:
            handle.remove()


def tokens_to_grid(tokens, grid_shape):
    """[1, N, C] -> [C, F, H, W], frame-major tokens."""
    return tokens[0].transpose(0, 1).reshape(-1, *grid_shape)


def run_pipeline_with_probe(backbone, frames, prompt, noise, layers, step, guidance_scale=1.0, negative=None):
    pipe = make_pipeline(backbone)
    probe = PipelineResidualProbe(backbone.transformer, layers, step, guidance_scale > 1)

    def stop_after_step(pipeline, i, t, kwargs):  # the pipeline's own interrupt flag: skip the remaining steps
        if i >= step:
            pipeline._interrupt = True
        return {}

    try:
        pipe(
            video=[PIL.Image.fromarray(f) for f in frames],
            prompt_embeds=prompt,
            negative_prompt_embeds=negative,
            height=HEIGHT,
            width=WIDTH,
            num_frames=NUM_FRAMES,
            num_inference_steps=50,
            guidance_scale=guidance_scale,
            latents=noise.clone(),
            output_type="latent",
            callback_on_step_end=stop_after_step,
        )
    finally:
        probe.remove()
    return probe.record


@pytest.mark.parametrize("guidance_scale", [1.0, 5.0])
def test_captured_residual_equals_unmodified_pipeline(backbone, frames, prompt, guidance_scale):
    noise = backbone.initial_noise("arctic/s01/000000", NUM_FRAMES, HEIGHT, WIDTH)
    negative = tiny_prompt_embeds(backbone.text_dim, seed=1) if guidance_scale > 1 else None
    # Steps past the first two exercise UniPC's multistep predictor-corrector; the schedule itself (step 34 ->
    # timestep 702) is pinned in test_schedule_matches_documented_values.
    step, layers = (12, [14, 15, 29]) if guidance_scale == 1.0 else (4, [8, 15])
    record = run_pipeline_with_probe(backbone, frames, prompt, noise, layers, step, guidance_scale, negative)

    context = backbone.vace_context(frames)
    torch.testing.assert_close(context, record["control"], rtol=0, atol=0)  # same control, bit for bit
    assert int(record["timestep"][0]) == schedule_provenance(SamplerSettings(), [f"L1_s{step}"])["timesteps"][step]

    sampler = SamplerSettings(guidance_scale=guidance_scale)
    ours = backbone.extract(
        context,
        prompt,
        [Tap(layer, step) for layer in layers],
        noise=noise,
        sampler=sampler,
        negative_prompt_embeds=negative,
    )
    grid = (3, 2, 3)
    for layer in layers:
        expected = tokens_to_grid(record[("block_out", layer)], grid)
        if layer in backbone.transformer.config.vace_layers:
            # The pipeline adds scale * hint after the block; check that is what the next block received.
            expected = expected + tokens_to_grid(record[("hint", layer)], grid) * 1.0
            torch.testing.assert_close(expected, tokens_to_grid(record[("next_in", layer)], grid), rtol=0, atol=0)
            assert record[("hint", layer)].abs().max() > 0.1  # the hint is a real contribution, not a no-op
        elif ("next_in", layer) in record:
            torch.testing.assert_close(expected, tokens_to_grid(record[("next_in", layer)], grid), rtol=0, atol=0)
        got = ours[f"L{layer}_s{step}"]
        assert got.shape == (backbone.hidden_size, 3, 2, 3) and got.dtype == torch.float32
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_full_call_velocity_equals_diffusers_forward(backbone):
    generator = torch.Generator().manual_seed(3)
    latents = torch.randn(1, 16, 3, 4, 6, generator=generator)
    context = torch.randn(1, 96, 3, 4, 6, generator=generator)
    text = tiny_prompt_embeds(backbone.text_dim, seed=2)
    timestep = torch.tensor([702])
    with torch.no_grad():
        reference = backbone.transformer(
            hidden_states=latents, timestep=timestep, encoder_hidden_states=text, control_hidden_states=context
        ).sample
        ours = vace_forward(backbone.transformer, latents, timestep, text, context)
    torch.testing.assert_close(ours.velocity, reference, rtol=1e-6, atol=1e-6)


def test_early_exit_gives_identical_activations(backbone, frames, prompt):
    context = backbone.vace_context(frames)
    noise = backbone.initial_noise("a/b/000081", NUM_FRAMES, HEIGHT, WIDTH)
    sampler = SamplerSettings(num_steps=6)
    taps = ["L3_s5", "L15_s5"]
    early = backbone.extract(context, prompt, taps, noise=noise, sampler=sampler, early_exit=True)
    full = backbone.extract(context, prompt, taps, noise=noise, sampler=sampler, early_exit=False)
    for name in taps:
        assert torch.equal(early[name], full[name])
    # early exit at L15 runs 16 base blocks + 8 VACE blocks instead of 30 + 15
    assert backbone.pass_block_count(["L15_s34"], 50) == 34 * 45 + 24
    assert backbone.pass_block_count(["L15_s34"], 50, early_exit=False) == 35 * 45


def test_multi_tap_pass_equals_single_tap_passes(backbone, frames, prompt):
    context = backbone.vace_context(frames)
    noise = backbone.initial_noise("a/b/000162", NUM_FRAMES, HEIGHT, WIDTH)
    sampler = SamplerSettings(num_steps=8)
    taps = ["L8_s2", "L15_s2", "L29_s4", "L15_s6", "L0_s6"]
    together = backbone.extract(context, prompt, taps, noise=noise, sampler=sampler)
    assert sorted(together) == sorted(taps)
    for name in taps:
        alone = backbone.extract(context, prompt, [name], noise=noise, sampler=sampler)
        torch.testing.assert_close(together[name], alone[name], rtol=0, atol=0)
    # different steps of the same layer really differ (the pass moved along the trajectory)
    assert not torch.allclose(together["L15_s2"], together["L15_s6"])


def test_noise_is_deterministic_per_segment_and_differs_between_segments():
    shape = (1, 16, 3, 4, 6)
    a1, a2 = segment_noise(0, "arctic/s01/000000", shape), segment_noise(0, "arctic/s01/000000", shape)
    b = segment_noise(0, "arctic/s01/000081", shape)
    c = segment_noise(1, "arctic/s01/000000", shape)
    assert torch.equal(a1, a2)
    assert not torch.allclose(a1, b) and not torch.allclose(a1, c)
    digest = hashlib.sha256(b"vidihand-noise:0:arctic/s01/000000").digest()
    assert segment_seed(0, "arctic/s01/000000") == int.from_bytes(digest[:8], "big") & ((1 << 63) - 1)
    # stable across processes whatever Python's hash salt is
    code = "from vidihand.backbone import segment_seed; print(segment_seed(0, 'arctic/s01/000000'))"
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "PYTHONHASHSEED": "12345"},
        cwd=os.path.dirname(os.path.dirname(__file__)),
    )
    assert int(out.stdout) == segment_seed(0, "arctic/s01/000000")


def test_schedule_matches_documented_values():
    record = schedule_provenance(SamplerSettings(), ["L15_s34"])
    assert len(record["timesteps"]) == 50 and len(record["sigmas"]) == 51
    assert record["timesteps"][:3] == [999, 995, 991] and record["timesteps"][-1] == 96
    assert record["taps"]["L15_s34"]["timestep"] == 702
    assert record["taps"]["L15_s34"]["sigma"] == pytest.approx(0.702408, abs=1e-6)
    assert record["taps"]["L15_s34"]["tau"] == pytest.approx(0.68)


def test_tap_parsing_and_validation():
    assert Tap.parse("L15_s34") == Tap(15, 34) and Tap(15, 34).name == "L15_s34"
    assert parse_taps(["L15_s34", (15, 34), Tap(8, 3)], 30, 50) == [Tap(8, 3), Tap(15, 34)]
    with pytest.raises(ValueError, match="L30_s1"):
        parse_taps(["L30_s1"], 30, 50)
    with pytest.raises(ValueError, match="L<layer>_s<step>"):
        Tap.parse("layer15")


def test_vace_context_layout(backbone, frames):
    context = backbone.vace_context(frames)
    assert context.shape == (1, 96, 3, 4, 6)
    assert torch.equal(context[:, 32:], torch.ones(1, 64, 3, 4, 6))  # mask all ones (DESIGN §3)
    # inactive half is the clip-independent encoding of an all-zero video; reactive half depends on the clip
    other = backbone.vace_context(255 - frames)
    assert torch.equal(context[:, :16], other[:, :16])
    assert not torch.allclose(context[:, 16:32], other[:, 16:32])
    with pytest.raises(ValueError, match="4k\\+1"):
        backbone.vace_context(frames[:8])


def test_bf16_autocast_path_runs_and_tracks_fp32(frames):
    fp32, bf16 = Backbone.tiny(seed=0), Backbone.tiny(seed=0, precision="bf16")
    params = dict(bf16.transformer.named_parameters())
    assert params["blocks.0.attn1.to_q.weight"].dtype == torch.bfloat16
    assert params["blocks.0.scale_shift_table"].dtype == torch.float32  # kept fp32, as from_pretrained does
    prompt = tiny_prompt_embeds(fp32.text_dim)
    noise = fp32.initial_noise("a/b/000000", NUM_FRAMES, HEIGHT, WIDTH)
    sampler = SamplerSettings(num_steps=4)
    a = fp32.extract(fp32.vace_context(frames), prompt, ["L15_s1"], noise=noise, sampler=sampler)["L15_s1"]
    b = bf16.extract(
        bf16.vace_context(frames), prompt, ["L15_s1"], noise=noise, sampler=sampler, out_dtype=torch.float16
    )["L15_s1"]
    assert b.dtype == torch.float16 and b.shape == a.shape
    assert not torch.equal(a.half(), b)  # really computed in bf16
    assert ((b.float() - a).norm() / a.norm()).item() < 0.05
    # the residual stream stays bf16 through a VACE layer (the hint scale must not promote it to float32)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        partial = vace_forward(
            bf16.transformer,
            noise,
            torch.tensor([999]),
            prompt,
            bf16.vace_context(frames),
            capture_layers=[0, 1],
            stop_after_layer=1,
        )
    assert partial.velocity is None
    assert partial.residuals[0].dtype == partial.residuals[1].dtype == torch.bfloat16


def test_local_folder_round_trip_and_missing_parts(backbone, tmp_path, frames, prompt):
    folder = tmp_path / "wan_vace_tiny"
    make_pipeline(backbone).save_pretrained(folder)
    loaded = build_backbone({"source": "folder", "path": str(folder), "precision": "fp32"})
    assert loaded.weights_hash() == backbone.weights_hash()
    assert loaded.identity()["transformer_config"]["vace_layers"] == list(range(0, 30, 2))

    (folder / "vae" / "diffusion_pytorch_model.safetensors").unlink()
    (folder / "transformer" / "config.json").unlink()
    with pytest.raises(FileNotFoundError) as error:
        Backbone.from_folder(folder)
    message = str(error.value)
    assert "vae/diffusion_pytorch_model.safetensors" in message and "transformer/config.json" in message
    with pytest.raises(FileNotFoundError, match="text_encoder/ \\(the whole folder\\)"):
        check_local_folder(folder, components=("text_encoder",))


def test_bf16_folder_loads_straight_into_the_backbone_precision(backbone, tmp_path):
    """The real folder stores bfloat16. Loading it for precision=bf16 goes straight to bfloat16 (norms
    and modulation float32) with the very tensors of the old path (load as float32, then cast), so a
    real-size load never holds the model in both precisions; precision=fp32 gets float32 throughout."""
    from vidihand.backbone.models import load_folder_models

    folder = tmp_path / "wan_vace_bf16"
    stored = copy.deepcopy(backbone.transformer).to(torch.bfloat16)
    WanVACEPipeline(
        tokenizer=None, text_encoder=None, vae=backbone.vae, scheduler=make_scheduler(50, 5.0), transformer=stored
    ).save_pretrained(folder)

    direct = Backbone.from_folder(folder, precision="bf16")
    dtypes = {name: p.dtype for name, p in direct.transformer.named_parameters()}
    assert dtypes["blocks.0.ffn.net.0.proj.weight"] == dtypes["vace_blocks.0.attn1.to_q.weight"] == torch.bfloat16
    assert dtypes["scale_shift_table"] == dtypes["blocks.0.norm2.weight"] == torch.float32
    assert dtypes["condition_embedder.time_embedder.linear_1.weight"] == torch.float32
    transformer, vae = load_folder_models(folder, dtype=torch.float32)  # the old path: float32, then cast
    assert all(p.dtype == torch.float32 for p in transformer.parameters())
    assert direct.weights_hash() == Backbone(transformer, vae, precision="bf16").weights_hash()
    assert all(p.dtype == torch.float32 for p in Backbone.from_folder(folder).transformer.parameters())


def test_sharded_index_lists_missing_shards(tmp_path):
    component = tmp_path / "transformer"
    component.mkdir(parents=True)
    (tmp_path / "model_index.json").write_text("{}")
    (component / "config.json").write_text("{}")
    index = {
        "weight_map": {
            "a": "diffusion_pytorch_model-00001-of-00002.safetensors",
            "b": "diffusion_pytorch_model-00002-of-00002.safetensors",
        }
    }
    (component / "diffusion_pytorch_model.safetensors.index.json").write_text(json.dumps(index))
    (component / "diffusion_pytorch_model-00001-of-00002.safetensors").write_bytes(b"")
    with pytest.raises(FileNotFoundError) as error:
        check_local_folder(tmp_path, components=("transformer",))
    assert "transformer/diffusion_pytorch_model-00002-of-00002.safetensors" in str(error.value)
    assert "00001-of-00002" not in str(error.value)


def test_vace_checkpoint_round_trip_and_errors(tmp_path):
    source, target = Backbone.tiny(seed=1), Backbone.tiny(seed=0)
    names = vace_branch_parameter_names(source.transformer)
    assert names and all(n.startswith(("vace_blocks.", "vace_patch_embedding.")) for n in names)
    assert "vace_blocks.0.proj_in.weight" in names and "blocks.0.attn1.to_q.weight" not in names
    base_before = {k: v.clone() for k, v in target.transformer.state_dict().items() if k not in names}
    hash_before = target.weights_hash()

    path = tmp_path / "vace.safetensors"
    save_vace_checkpoint(source.transformer, path, metadata={"step": "10"})
    checkpoint_hash = target.apply_vace_checkpoint(path)
    state, source_state = target.transformer.state_dict(), source.transformer.state_dict()
    assert all(torch.equal(state[n], source_state[n]) for n in names)
    assert all(torch.equal(state[n], v) for n, v in base_before.items())  # base DiT untouched
    assert checkpoint_hash == tensors_hash({n: source_state[n] for n in names})
    assert target.weights_hash() != hash_before
    assert target.identity()["vace_checkpoint_hash"] == checkpoint_hash

    tensors = read_vace_checkpoint(target.transformer, path)
    from safetensors.torch import save_file

    extra = dict(tensors, **{"blocks.0.scale_shift_table": state["blocks.0.scale_shift_table"]})
    save_file(extra, str(tmp_path / "extra.safetensors"))
    with pytest.raises(ValueError, match="outside the VACE branch: blocks.0.scale_shift_table"):
        target.apply_vace_checkpoint(tmp_path / "extra.safetensors")
    missing = {k: v for k, v in tensors.items() if k != "vace_blocks.3.proj_out.bias"}
    save_file(missing, str(tmp_path / "missing.safetensors"))
    with pytest.raises(ValueError, match="missing VACE tensors: vace_blocks.3.proj_out.bias"):
        target.apply_vace_checkpoint(tmp_path / "missing.safetensors")
    wrong = dict(tensors, **{"vace_patch_embedding.bias": torch.zeros(5)})
    save_file(wrong, str(tmp_path / "wrong.safetensors"))
    with pytest.raises(ValueError, match="shape mismatches: vace_patch_embedding.bias"):
        target.apply_vace_checkpoint(tmp_path / "wrong.safetensors")


def test_weights_hash_is_content_hash():
    a, b, c = Backbone.tiny(seed=0), Backbone.tiny(seed=0), Backbone.tiny(seed=2)
    assert a.weights_hash() == b.weights_hash() != c.weights_hash()
    assert a.weights_hash().startswith("sha256:")
    t = {"x": torch.arange(4.0)}
    assert tensors_hash(t) != tensors_hash({"x": torch.arange(4.0).double()})  # dtype is part of the content
    assert tensors_hash(t) != tensors_hash({"y": torch.arange(4.0)})


def test_extract_segment_from_config(frames):
    backbone = build_backbone(TINY_BACKBONE)
    prompt = prompt_embeddings(TINY_BACKBONE, backbone)
    assert prompt.shape == (1, 512, 32)
    assert prompt[0, :8].abs().sum() > 0 and torch.equal(prompt[0, 8:], torch.zeros(504, 32))
    sampler = {"num_steps": 5, "base_seed": 3}
    first = backbone.extract_segment(frames, "synthetic/seq0/000000", prompt, ["L15_s3"], sampler=sampler)
    again = backbone.extract_segment(frames, "synthetic/seq0/000000", prompt, ["L15_s3"], sampler=sampler)
    other = backbone.extract_segment(frames, "synthetic/seq0/000009", prompt, ["L15_s3"], sampler=sampler)
    assert torch.equal(first["L15_s3"], again["L15_s3"])
    assert not torch.allclose(first["L15_s3"], other["L15_s3"])
    with pytest.raises(ValueError, match="negative_prompt_embeds"):
        backbone.extract_segment(frames, "s", prompt, ["L15_s3"], sampler={"num_steps": 5, "guidance_scale": 3.0})


def test_encode_prompt_from_local_folder_zero_pads_to_512(tmp_path):
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast, UMT5Config, UMT5EncoderModel

    from vidihand.backbone import encode_prompt

    # A tiny umT5 folder built offline: word-level tokenizer that appends </s>, random 1-layer encoder.
    vocab = {"<pad>": 0, "</s>": 1, "<unk>": 2, "a": 3, "hand": 4, "video": 5, "&": 6}
    tokenizer = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tokenizer.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
    fast = PreTrainedTokenizerFast(tokenizer_object=tokenizer, pad_token="<pad>", eos_token="</s>", unk_token="<unk>")
    fast.save_pretrained(tmp_path / "tokenizer")
    torch.manual_seed(0)
    encoder = UMT5EncoderModel(UMT5Config(vocab_size=7, d_model=16, d_kv=4, d_ff=32, num_layers=1, num_heads=2))
    encoder.eval().save_pretrained(tmp_path / "text_encoder")
    (tmp_path / "model_index.json").write_text("{}")

    embeds = encode_prompt(tmp_path, "a  hand &amp;amp; video ")  # cleaned to "a hand & video"
    assert embeds.shape == (1, 512, 16)
    ids = torch.tensor([[3, 4, 6, 5, 1]])
    with torch.no_grad():
        expected = encoder(ids, torch.ones_like(ids)).last_hidden_state
    torch.testing.assert_close(embeds[:, :5], expected, rtol=1e-5, atol=1e-5)
    assert torch.equal(embeds[0, 5:], torch.zeros(507, 16))
