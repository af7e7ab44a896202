"""Each stage's typed settings read its conf/stages group as composed, and name a missing key;
the actor set-up every model-holding stage shares."""

from __future__ import annotations

import pytest
import torch

from pipeline.config import load_config
from pipeline.stage import PipelineError


@pytest.fixture(scope="module")
def cfg():
    return load_config([])


def test_the_typed_settings_hold_conf_defaults(cfg):
    from stages.decode import DecodeSettings
    from stages.encode import EncodeSettings
    from stages.extract import ExtractSettings
    from stages.infer import InferSettings
    from stages.predict import PredictSettings

    assert DecodeSettings.from_config(cfg) == DecodeSettings(64, "sample", 1, None, None)
    extract = ExtractSettings.from_config(cfg)
    assert (extract.dtype, extract.codec, extract.shard_segments, extract.splits) == ("float16", "none", 8, None)
    assert PredictSettings.from_config(cfg) == PredictSettings("test", None, 1, 0)
    infer = InferSettings.from_config(cfg)
    assert (infer.inputs, infer.frames_fps, infer.score_threshold, infer.overlay, infer.keep_features) == (
        [],
        30.0,
        0.5,
        True,
        False,
    )
    encode = EncodeSettings.from_config(cfg)
    assert (encode.kinds, encode.splits, encode.targets, encode.alpha) == (
        ["skeleton", "mesh"],
        ["train"],
        "render",
        0.6,
    )
    assert encode.dtype == "float32"  # encode.dtype null: the synthetic dataset's storage.latents default


def test_overrides_reach_the_typed_settings():
    from stages.infer import InferSettings

    s = InferSettings.from_config(load_config(["infer.inputs=clip.mp4", "infer.frames_fps=25", "infer.num_gpus=1"]))
    assert (
        [p.rsplit("/", 1)[-1] for p in s.inputs] == ["clip.mp4"]
        and s.frames_fps == 25.0
        and isinstance(s.frames_fps, float)
        and s.num_gpus == 1
    )


def test_a_missing_key_is_named_with_the_file_that_sets_it(cfg):
    from stages.predict import PredictSettings

    partial = {**cfg, "predict": {k: v for k, v in cfg["predict"].items() if k != "split"}}
    with pytest.raises(PipelineError, match=r"no predict.split: conf/stages/predict.yaml sets it"):
        PredictSettings.from_config(partial)
    with pytest.raises(PipelineError, match=r"no predict.split, predict.datasets, predict.num_cpus"):
        PredictSettings.from_config({})


def test_an_actor_gets_its_cpus_as_torch_threads_and_cuda_only_when_given_a_gpu_and_one_is_there():
    from pipeline.actor_setup import actor_resources, configure_actor

    assert actor_resources(2.0, 0) == {"num_gpus": 0.0, "torch_threads": 2}
    before = torch.get_num_threads()
    try:
        assert configure_actor(actor_resources(0.5, 0)) == "cpu" and torch.get_num_threads() == 1  # at least one
        assert configure_actor(actor_resources(2, 1)) == ("cuda" if torch.cuda.is_available() else "cpu")
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
