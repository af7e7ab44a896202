"""What every model-holding actor does first: its torch threads and its device, from its stage's resources.

A stage with an actor pool (`encode`, `extract`, `predict`, `infer`) puts `actor_resources`
into its actor payload; the actor's setup function (`Stage.actor_setup`) calls
`configure_actor` before it builds its model. One rule for all of them: torch's intra-op
threads are the CPUs Ray gave the actor (at least one), and the model goes to CUDA only when
the actor was given a GPU and one is visible, so a GPU setting on a machine without one runs
on the CPU instead of failing.
"""

from __future__ import annotations


def actor_resources(num_cpus: float, num_gpus: float) -> dict:
    """The part of an actor payload `configure_actor` reads: {"num_gpus", "torch_threads"}.

    Args:
        num_cpus: the stage's `num_cpus` (CPUs Ray reserves per actor; torch gets its integer part).
        num_gpus: the stage's `num_gpus` (GPUs per actor; fractions share one).
    """
    return {"num_gpus": float(num_gpus), "torch_threads": int(num_cpus)}


def configure_actor(payload: dict) -> str:
    """Set this process's torch threads; return the device the actor's model goes to ("cuda" | "cpu")."""
    import torch

    torch.set_num_threads(max(1, payload["torch_threads"]))
    return "cuda" if payload["num_gpus"] > 0 and torch.cuda.is_available() else "cpu"
