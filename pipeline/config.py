"""The pipeline's config: where it lives, its plain form (what every job and stage is handed), and
the same composition as the CLI's from Python (benchmarks, notebooks, tests)."""

from __future__ import annotations

from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")


def load_config(overrides: list[str] | None = None) -> dict:
    """The resolved, plain-dict config for these Hydra overrides, path options absolute (as a CLI job's);
    a mandatory value left unset that another refers to is a PipelineError naming it."""
    return plain_config(compose_config(overrides))


def compose_config(overrides: list[str] | None = None) -> DictConfig:
    """The composed Hydra config for these overrides, unresolved: what the CLI composes for one job.
    An override naming a key or a group option that does not exist raises Hydra's error."""
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        return compose(config_name="config", overrides=list(overrides or []))


def plain_config(cfg: DictConfig) -> dict:
    """The job's config as plain values, every path option absolute (pipeline/paths.py: workers on
    other nodes must not resolve a relative path against their own working directory).

    A mandatory value nobody set (`???`) that another value refers to (e.g. `hand_model.path`, which
    each MANO dataset passes its source) cannot be resolved: that is a PipelineError naming every
    unset key, not OmegaConf's traceback."""
    from omegaconf.errors import InterpolationToMissingValueError, MissingMandatoryValue

    from pipeline.errors import PipelineError
    from pipeline.paths import absolute_paths

    try:
        plain = OmegaConf.to_container(cfg, resolve=True)
    except (MissingMandatoryValue, InterpolationToMissingValueError):
        unset = [k for k in _unset_keys(OmegaConf.to_container(cfg, resolve=False)) if not k.startswith("hydra.")]
        raise PipelineError(
            "invalid config:\n  "
            + "\n  ".join(f"{key} is not set (???); give it on the command line, e.g. {key}=..." for key in unset)
        ) from None
    return absolute_paths(plain)


def _unset_keys(node, prefix: str = "") -> list[str]:
    """Every dotted key of an unresolved plain config that still holds Hydra's `???`."""
    if node == "???":
        return [prefix]
    if isinstance(node, dict):
        return [k for name, v in node.items() for k in _unset_keys(v, f"{prefix}.{name}" if prefix else str(name))]
    return []
