"""Compose the pipeline's config from Python (benchmarks, notebooks, tests) exactly as the CLI does."""

from __future__ import annotations

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from pipeline.cli import CONF_DIR, _plain


def load_config(overrides: list[str] | None = None) -> dict:
    """The resolved, plain-dict config for these Hydra overrides, path options absolute (as a CLI job's);
    a mandatory value left unset that another refers to is a PipelineError naming it."""
    return _plain(compose_config(overrides))


def compose_config(overrides: list[str] | None = None) -> DictConfig:
    """The composed Hydra config for these overrides, unresolved: what the CLI composes for one job.
    An override naming a key or a group option that does not exist raises Hydra's error."""
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        return compose(config_name="config", overrides=list(overrides or []))
