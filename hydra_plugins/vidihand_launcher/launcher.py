"""The `vidihand` Hydra launcher (`hydra/launcher: vidihand`, set in conf/config.yaml).

Hydra's sweeper expands `-m` (command-line sweeps and `hydra.sweeper.params`) into one list of
overrides per job and hands the list here. For `run` the launcher composes each job's config and
passes the whole sweep to `pipeline.sweep.run_sweep`, which runs the jobs concurrently on one Ray
cluster; any other command's multirun (`status -m`) runs in this process job after job, as Hydra's
basic launcher does. Hydra requires launchers to live in the `hydra_plugins` package.
"""

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from hydra._internal.core_plugins.basic_launcher import BasicLauncher
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from hydra.core.utils import JobReturn, JobStatus, filter_overrides, setup_globals
from omegaconf import OmegaConf, open_dict

log = logging.getLogger(__name__)


@dataclass
class VidihandLauncherConf:
    _target_: str = "hydra_plugins.vidihand_launcher.launcher.VidihandLauncher"


ConfigStore.instance().store(group="hydra/launcher", name="vidihand", node=VidihandLauncherConf, provider="vidihand")


class VidihandLauncher(BasicLauncher):
    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        from pipeline import sweep
        from pipeline.config import plain_config

        if sweep.COMMAND["name"] != "run":
            return super().launch(job_overrides, initial_job_idx)
        setup_globals()
        sweep_dir = Path(str(self.config.hydra.sweep.dir))  # resolved once: `${now:...}` for the whole sweep
        entries, returns = [], []
        for idx, overrides in enumerate(job_overrides):
            job_config = self.hydra_context.config_loader.load_sweep_config(self.config, list(overrides))
            with open_dict(job_config):
                job_config.hydra.job.id = initial_job_idx + idx
                job_config.hydra.job.num = initial_job_idx + idx
            HydraConfig.instance().set_config(job_config)
            task = OmegaConf.masked_copy(job_config, [k for k in job_config if k != "hydra"])
            entries.append((list(filter_overrides(overrides)), plain_config(task)))
            ret = JobReturn(overrides=list(overrides), cfg=task, hydra_cfg=job_config, working_dir=str(sweep_dir))
            returns.append(ret)
        code = sweep.run_sweep(entries, sweep_dir)
        sweep.RESULT["code"] = max(sweep.RESULT["code"], code)
        for ret in returns:
            ret.status = JobStatus.COMPLETED
            ret.return_value = code
        return returns
