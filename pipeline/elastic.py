"""Elastic Ray Train phases: a worker range `[min, max]` that only ever runs on sizes that keep the
global batch.

Ray Train V2 (the default of the Ray the lock pins, 2.61; `RAY_TRAIN_V2_ENABLED=0` selects V1,
which has no elastic training) takes `ScalingConfig(num_workers=(min, max))` and starts, restarts after a
lost worker, and every `elastic_resize_monitor_interval_s` resizes, the worker group to as many
workers as the cluster has room for, capped at max. It knows nothing of our global batch: with
room for 3 workers it would start 3, which do not divide a global batch of 16. `DividingPolicy`
is Ray's elastic policy with one change: the count it finds room for is rounded down to the
largest size of the range that divides the global batch (vidihand/training/batching.py:
`usable_world_sizes`); pipeline/settings.py refuses a range whose ends do not.

Ray Train has no public hook for the scaling policy, so `trainer_class` overrides the trainer's
`_initialize_and_run_controller` (one line: the policy it hands the controller) — internal API
of the Ray the lock pins; `check_ray_supports_it` fails loudly where that changed.
"""

from __future__ import annotations

from ray.train.v2._internal.constants import V2_ENABLED_ENV_VAR, is_v2_enabled
from ray.train.v2._internal.execution.scaling_policy import ElasticScalingPolicy

from vidihand.training.batching import largest_usable


class DividingPolicy(ElasticScalingPolicy):
    """Ray's elastic policy, placing only world sizes among `sizes` (see the module docstring)."""

    def __init__(self, scaling_config, sizes: list[int]):
        super().__init__(scaling_config)
        self.sizes = sorted(int(s) for s in sizes)

    def _count_possible_workers(self, reserved_resources) -> int:
        # Below the smallest usable size this is 0: Ray then waits (below min_workers) as it would.
        return largest_usable(self.sizes, super()._count_possible_workers(reserved_resources))


def check_ray_supports_it() -> None:
    """Refuse an elastic range where this Ray cannot run one (V1 selected, or the hook moved)."""
    if not is_v2_enabled():
        raise RuntimeError(
            f"an elastic worker range needs Ray Train V2, and {V2_ENABLED_ENV_VAR}=0 selects V1 here: unset it, "
            "or give a fixed number of workers"
        )
    from ray.train.v2.api.data_parallel_trainer import DataParallelTrainer

    if not hasattr(DataParallelTrainer, "_initialize_and_run_controller"):
        raise RuntimeError(
            "this Ray's Train has no DataParallelTrainer._initialize_and_run_controller, where the pipeline "
            "sets its elastic policy (pipeline/elastic.py): use the Ray of requirements/lock.txt, or a fixed "
            "number of workers"
        )


def trainer_class(base, sizes: list[int]):
    """`base` (TorchTrainer) whose controller uses `DividingPolicy(sizes)`."""

    class ElasticTrainer(base):
        def _initialize_and_run_controller(self, **controller_init_kwargs):
            controller_init_kwargs["scaling_policy"] = DividingPolicy(self.scaling_config, sizes)
            return super()._initialize_and_run_controller(**controller_init_kwargs)

    return ElasticTrainer
