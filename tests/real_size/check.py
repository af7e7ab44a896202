"""`make check-real-size`: the real Wan2.1-VACE-1.3B architecture through the CLI, on the CPU.

    python tests/real_size/check.py                       # folder cached under .cache/real_size/, reused
    python tests/real_size/check.py --folder DIR --keep   # elsewhere; keep the run tree (else deleted)

Every test uses the tiny backbone (hidden size 32). This check runs what a user's first real
run runs, at the real size with random weights (tests/real_size/folder.py writes the folder:
the real transformer and VAE configs, bfloat16 safetensors, an umT5-class text encoder of
width 4096), on one 9-frame 64x64 clip, small enough for a 2-core machine:

  decode, render, encode   the synthetic dataset at 64x64 (one sequence of 9 frames)
  finetune                 one step of finetune=paper's joint phase (VACE branch only, gradient
                           checkpointing on, batch 1), on that sequence's skeleton overlays
  extract                  backbone=wan2_1_vace_1_3b at L15_s34 and L14_s34 (a VACE layer), and
                           L15_s2, in one pass: 35 transformer calls of the 50-step schedule, the
                           last stopped after block 15
  train_decoder, export    a tiny decoder on L15_s2's 1536-channel features, one step: the bundle
  infer                    that bundle on a 9-frame video (3 transformer calls: the bundle's step)

and asserts on what each wrote: features [1536, 3, 4, 4] per tap and finite, a VACE-branch
checkpoint of 0.73 B parameters whose tensors differ from the folder's, the bundle naming the
real backbone, a prediction for each of the 9 frames. It prints one JSON line per stage (seconds,
peak RSS of the process tree: the CLI, its Ray processes and workers) and a summary.

On the CPU the backbone runs in float32 (`backbone.precision=fp32`): without AVX512-BF16 a
bfloat16 matmul is ~10x slower than a float32 one here, and bf16 autocast is what the GPU check
(benchmarks/gpu_check.py) measures. The run tree lives in a temporary folder deleted at the end
(`--keep` keeps it); the 4.6 GB model folder is cached (ignored by git) so a rerun skips writing it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import psutil  # noqa: E402
from folder import folder_bytes, write_folder  # noqa: E402

DEFAULT_FOLDER = REPO / ".cache" / "real_size" / "Wan2.1-VACE-1.3B-random"
FRAMES, SIZE = 9, 64
HIDDEN = 1536
# What one fine-tune step holds at real size on the CPU (float32, as finetune.precision=auto has it
# there): the whole transformer's float32 weights, the VACE branch's gradients and AdamW's two moments.
PARAMETERS, VACE_PARAMETERS = 2_153_972_032, 734_975_232
FINETUNE_BYTES = 4 * PARAMETERS + 4 * VACE_PARAMETERS + 8 * VACE_PARAMETERS


# The bundle's tap: infer samples up to its step for every window, so an early one keeps `infer` at
# 3 transformer calls; it is captured in the same pass as the deep taps.
BUNDLE_TAP = "L15_s2"


def taps(step: int) -> tuple[str, str]:
    """Block 15 (no hint) and block 14 (a VACE layer: its hint is added) at one sampling step."""
    return f"L15_s{step}", f"L14_s{step}"


def extract_taps(step: int) -> list[str]:
    return sorted({*taps(step), BUNDLE_TAP})


def overrides(root: Path, folder: Path, step: int, finetune: bool) -> list[str]:
    """The CLI's arguments shared by every stage (one run tree, one config)."""
    tuning = [
        # One fine-tune step of the paper's joint phase on that sequence.
        "finetune=paper",
        "finetune.order=[joint]",
        "finetune.phases.joint.datasets=[synthetic]",
        "finetune.phases.joint.steps=1",
        "finetune.phases.joint.batch_size=1",
        "finetune.phases.joint.checkpoint_every=1",
        "finetune.phases.joint.log_every=1",
        "finetune.gradient_checkpointing=true",
    ]
    return [
        f"paths.root={root}",
        "ray.num_cpus=2",
        # The backbone a user names, with this folder.
        "backbone=wan2_1_vace_1_3b",
        f"backbone.path={folder}",
        "backbone.prompt='two hands'",
        "backbone.precision=fp32",
        # One sequence of 9 frames at 64x64, all of it train.
        "dataset.kwargs.num_sequences=1",
        f"dataset.kwargs.frames_per_sequence={FRAMES}",
        f"dataset.kwargs.width={SIZE}",
        f"dataset.kwargs.height={SIZE}",
        "dataset.kwargs.test_fraction=0.0",
        f"dataset.segment.num_frames={FRAMES}",
        f"dataset.preprocess.height={SIZE}",
        *(tuning if finetune else ["finetune.enabled=false"]),
        # Both taps in one pass; one actor (each holds the whole model).
        f"extract.taps=[{','.join(extract_taps(step))}]",
        "extract.num_actors=1",
        "encode.num_actors=1",
        f"decoder.tap={BUNDLE_TAP}",
        "decoder.train.batch_size=1",
        "decoder.train.steps=1",
        "decoder.train.checkpoint_every=1",
        "decoder.train.log_every=1",
        "infer.num_actors=1",
    ]


class TreeMemory:
    """Peak RSS of a process and all its descendants, sampled every `interval` seconds.

    `peak_total` sums the tree (pages shared between processes count once per process: an upper
    bound); `peak_process` is the largest single process (the worker holding the model)."""

    def __init__(self, pid: int, interval: float = 0.5):
        self.root, self.interval = psutil.Process(pid), interval
        self.peak_total = self.peak_process = 0
        self.peak_name = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        total = 0
        try:
            processes = [self.root, *self.root.children(recursive=True)]
        except psutil.Error:
            return
        for process in processes:
            try:
                rss = process.memory_info().rss
                name = " ".join(process.cmdline()[:3])[:80]
            except psutil.Error:
                continue
            total += rss
            if rss > self.peak_process:
                self.peak_process, self.peak_name = rss, name
        self.peak_total = max(self.peak_total, total)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._sample()
            self._stop.wait(self.interval)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def gib(n: int) -> float:
    return round(n / 2**30, 2)


def run_stage(stage: str, args: list[str], extra: list[str] = ()) -> dict:
    """`python -m pipeline run stage=STAGE ...` as a user types it; raises on a non-zero exit."""
    command = [sys.executable, "-m", "pipeline", "run", f"stage={stage}", *args, *extra]
    env = {**__import__("os").environ, "PYTHONPATH": str(REPO), "RAY_DISABLE_DOCKER_CPU_WARNING": "1"}
    start = time.perf_counter()
    with tempfile.TemporaryFile() as out:
        process = subprocess.Popen(command, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)
        memory = TreeMemory(process.pid)
        code = process.wait()
        memory.stop()
        out.seek(0)
        log = out.read().decode(errors="replace")
    record = {
        "stage": stage,
        "seconds": round(time.perf_counter() - start, 1),
        "peak_rss_gib": gib(memory.peak_process),
        "peak_rss_process": memory.peak_name,
        "peak_rss_tree_gib": gib(memory.peak_total),
        "exit": code,
    }
    print(json.dumps(record), flush=True)
    if code != 0:
        raise SystemExit(f"stage={stage} failed (exit {code}):\n{log[-6000:]}\n{' '.join(command)}")
    return record


def check_features(root: Path, step: int) -> dict:
    """Both taps: [N, 1536, F_lat, H_pat, W_pat] finite values, and the two taps differ."""
    import zarr

    from vidihand.backbone.cast import from_cache_array

    store = zarr.open_group(str(root / "features" / "features.zarr"), mode="r")
    grids = list(store.group_keys())
    assert len(grids) == 1, f"one clip size, one grid; found {grids}"
    group = store[grids[0]]
    shapes, values = {}, {}
    latent_frames, patches = (FRAMES - 1) // 4 + 1, SIZE // 16
    tap_names = taps(step)
    for tap in extract_taps(step):
        array = group[tap][:]
        shapes[tap] = list(array.shape)
        expected = [1, HIDDEN, latent_frames, patches, patches]
        assert list(array.shape) == expected, f"{tap}: shape {list(array.shape)}, expected {expected}"
        cache_dtype = "bfloat16" if array.dtype == np.uint16 else str(array.dtype)  # bf16 is stored as its bits
        values[tap] = from_cache_array(array, cache_dtype).float()
        assert bool(values[tap].isfinite().all()), f"{tap}: non-finite activations"
        assert float(values[tap].std()) > 0, f"{tap}: constant activations"
    assert not np.allclose(*(values[t].numpy() for t in tap_names)), "block 15 and block 14 gave one activation"
    return {"feature_shapes": shapes, "cache_dtype": cache_dtype}


def check_finetune(root: Path, folder: Path) -> dict:
    """The joint phase's VACE checkpoint: every VACE-branch tensor, at least one changed by the step."""
    import torch
    from safetensors import safe_open

    phase = root / "finetune" / "joint"
    checkpoints = sorted(phase.rglob("*.safetensors"))
    vace = [c for c in checkpoints if "vace" in c.name]
    assert vace, f"no VACE checkpoint under {phase}: {checkpoints}"
    changed, count = 0, 0
    with (
        safe_open(str(vace[-1]), framework="pt") as tuned,
        safe_open(str(folder / "transformer" / "diffusion_pytorch_model.safetensors"), framework="pt") as base,
    ):
        names = list(tuned.keys())
        assert names and all(n.startswith(("vace_blocks.", "vace_patch_embedding.")) for n in names)
        for name in names:
            after = tuned.get_tensor(name)
            count += after.numel()
            changed += int(not torch.equal(after.float(), base.get_tensor(name).float()))
    assert changed > 0, "one AdamW step changed no VACE tensor"
    assert 7.0e8 < count < 7.7e8, f"VACE branch has {count} parameters, expected ~0.735 B"
    result = json.loads((phase / "result.json").read_text())
    assert result["steps"] == 1 and result["parameters"]["trainable"] == count, result["parameters"]
    losses = result["final_losses"]
    assert losses and all(np.isfinite(v) for v in losses.values()), losses
    return {
        "vace_parameters": count,
        "vace_tensors_changed": changed,
        "finetune_losses": losses,
        "finetune_vace_sha256": result["vace_sha256"],
    }


def check_extract_used(root: Path, vace_sha256: str) -> None:
    """Extract ran the fine-tuned VACE branch: its provenance names the phase's checkpoint."""
    from cache_schema import artifact as art

    backbone = art.read_meta(root / "features").provenance_inputs["backbone"]
    assert backbone["vace_checkpoint_sha256"] == vace_sha256, backbone


def write_clip(path: Path) -> None:
    """A 9-frame 64x64 video of a moving bright square."""
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (SIZE, SIZE))
    for i in range(FRAMES):
        frame = np.full((SIZE, SIZE, 3), 40, np.uint8)
        frame[20:40, 5 + 3 * i : 25 + 3 * i] = (200, 180, 160)
        writer.write(frame)
    writer.release()


def check_infer(out: Path) -> dict:
    import pandas as pd

    folders = [p for p in out.iterdir() if p.is_dir() and (p / "hands.parquet").exists()]
    assert len(folders) == 1, f"one video in, one result folder out; found {list(out.iterdir())}"
    hands = pd.read_parquet(folders[0] / "hands.parquet")
    frames = sorted(set(hands["frame"].tolist())) if "frame" in hands else []
    assert frames == list(range(FRAMES)), f"predictions for frames {frames}, expected 0..{FRAMES - 1}"
    numeric = hands.select_dtypes("number").to_numpy(dtype=float)
    assert np.isfinite(numeric).all(), "non-finite values in hands.parquet"
    summary = json.loads((folders[0] / "summary.json").read_text())
    return {"infer_rows": len(hands), "infer_summary_keys": sorted(summary)}


def main() -> None:
    parser = argparse.ArgumentParser(description="the real-size Wan2.1-VACE-1.3B through the CLI on the CPU")
    parser.add_argument("--folder", type=Path, default=DEFAULT_FOLDER, help="where the model folder is (re)used")
    parser.add_argument("--root", type=Path, default=None, help="run tree (default: a temporary folder)")
    parser.add_argument("--keep", action="store_true", help="keep the run tree")
    parser.add_argument("--step", type=int, default=34, help="the taps' sampling step (34: the paper's L15_s34)")
    parser.add_argument(
        "--finetune",
        nargs="?",
        const="yes",
        default="no",
        choices=("yes", "no", "auto"),
        help=f"also one real-size fine-tune step (needs {FINETUNE_BYTES / 2**30:.1f} GiB more than the rest); "
        "auto: when this machine has that much memory available, else said and skipped (CI)",
    )
    args = parser.parse_args()
    available = psutil.virtual_memory().available
    room = available >= FINETUNE_BYTES + 2 * 2**30
    finetune = args.finetune == "yes" or (args.finetune == "auto" and room)
    if args.finetune == "auto" and not room:
        print(
            f"--finetune=auto: {available / 2**30:.1f} GiB available, one real-size fine-tune step needs "
            f"{(FINETUNE_BYTES + 2 * 2**30) / 2**30:.1f} GiB: skipping the fine-tune step",
            flush=True,
        )
    if args.finetune == "yes" and not room:
        raise SystemExit(
            f"--finetune: one real-size fine-tune step on the CPU holds {FINETUNE_BYTES / 2**30:.1f} GiB (float32 "
            f"weights, VACE gradients and AdamW state) and this machine has "
            f"{psutil.virtual_memory().available / 2**30:.1f} GiB available; run it without --finetune "
            "(benchmarks/gpu_check.py measures the real-size step on a GPU)"
        )

    start = time.perf_counter()
    t0 = time.perf_counter()
    folder = write_folder(args.folder).resolve()
    print(json.dumps({"stage": "folder", "seconds": round(time.perf_counter() - t0, 1), "bytes": folder_bytes(folder)}))
    root = (args.root or Path(tempfile.mkdtemp(prefix="vidihand-real-size-"))).resolve()
    common = overrides(root / "run", folder, args.step, finetune)
    tap = BUNDLE_TAP
    stages, report = [], {"folder": str(folder), "taps": extract_taps(args.step), "finetune": finetune}
    try:
        stages.append(run_stage("decode", common))
        if finetune:
            for stage in ("render", "encode", "finetune"):
                stages.append(run_stage(stage, common))
            report.update(check_finetune(root / "run", folder))
        stages.append(run_stage("extract", common))
        report.update(check_features(root / "run", args.step))
        if finetune:
            check_extract_used(root / "run", report["finetune_vace_sha256"])
        for stage in ("train_decoder", "export"):
            stages.append(run_stage(stage, common))
        bundle = json.loads((root / "run" / "model" / tap / "bundle.json").read_text())
        assert bundle["tap"] == tap and bundle["decoder"]["in_channels"] == HIDDEN, bundle
        clips = root / "clips"
        clips.mkdir(exist_ok=True)
        write_clip(clips / "clip.mp4")
        stages.append(run_stage("infer", common, [f"infer.inputs=[{clips}]", f"infer.output={root / 'infer'}"]))
        report.update(check_infer(root / "infer"))
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    report.update(
        {
            "stages": {s["stage"]: {k: s[k] for k in ("seconds", "peak_rss_gib", "peak_rss_tree_gib")} for s in stages},
            "peak_rss_gib": max(s["peak_rss_gib"] for s in stages),
            "seconds": round(time.perf_counter() - start, 1),
        }
    )
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
