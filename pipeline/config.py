"""Compose the pipeline's config from Python (benchmarks, notebooks, tests) exactly as the CLI does."""

from __future__ import annotations

from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from pipeline.cli import CONF_DIR


def load_config(overrides: list[str] | None = None) -> dict:
    """The resolved, plain-dict config for these Hydra overrides."""
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = compose(config_name="config", overrides=list(overrides or []))
    return OmegaConf.to_container(cfg, resolve=True)
