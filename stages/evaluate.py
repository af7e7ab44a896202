"""`evaluate`: score a predictions `hands` table → `metrics.json` + `report.md` + plots.

Two modes. With `evaluate.predictions` (and `ground_truth`, `cameras`) set, it scores any
method's table against any ground truth — nothing else in the pipeline is needed — on every
segment the cameras table lists, or on `evaluate.split` of them when that is set. Without them
it scores the `predict` stage's output on `evaluate.split` (null: test) against the segment store.
One computation, no Ray: scoring a full test split takes seconds (benchmarks/evaluate.py).
Beside the camera-frame metrics it reports W-MPJPE and WA-MPJPE (vidihand/evaluation/world.py) on
the segments whose frames have camera poses: the segment store's `camera_poses` table, or
`evaluate.camera_poses` with explicit tables; where there are none the two are null and a line says why.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cache_schema import artifact as art
from cache_schema import layout, tables
from cache_schema import predictions as preds
from cache_schema import segments as seg
from cache_schema.layout import COMPARISON_FILE, METRICS_FILE
from cache_schema.segments import CAMERA_POSES, CAMERAS, HANDS
from cache_schema.storage import ObjectPath, location, staged_output
from pipeline.context import RunContext
from pipeline.identity import hand_model_hash
from pipeline.stage import PipelineError, Stage, StageStatus, register
from stages.common import hand_model_folder, looking_settings, split_problems, unknown_datasets, viewer_problem


def _explicit(settings: dict) -> bool:
    return bool(settings.get("predictions"))


def _compare_tables(settings: dict) -> dict[str, Path]:
    """`evaluate.compare`: {method name: its `hands` table}, scored beside ours on the same ground truth."""
    compare = settings.get("compare") or {}
    if not isinstance(compare, dict):
        raise PipelineError(
            f"evaluate.compare must map method names to hands tables (e.g. +evaluate.compare.HaMeR=PRED.parquet), "
            f"got {compare!r}"
        )
    return {str(name): location(path) for name, path in sorted(compare.items())}


def _split_filter(cameras: pa.Table, hands: pa.Table, split: str) -> tuple[pa.Table, pa.Table]:
    cams = cameras.filter(pc.equal(cameras.column("split"), split))
    return cams, _segments_of(cams, hands)


def _segments_of(cams: pa.Table, hands: pa.Table) -> pa.Table:
    """The rows of `hands` whose segment is in `cams`."""
    return hands.filter(pc.is_in(hands.column("segment_id"), value_set=cams.column("segment_id")))


def _dataset_filter(cameras: pa.Table, datasets: list[str] | None, where: Path) -> pa.Table:
    """`evaluate.datasets`: the cameras of those datasets (all when None); a name not present is an error."""
    if not datasets:
        return cameras
    present = sorted(set(cameras.column("dataset").to_pylist()))
    unknown = sorted(set(datasets) - set(present))
    if unknown:
        raise PipelineError(f"evaluate.datasets names {unknown}, which {where} does not hold; it holds {present}")
    return cameras.filter(pc.is_in(cameras.column("dataset"), value_set=pa.array(list(datasets))))


def _check_scores(table: pa.Table, path: Path) -> None:
    """Scores are presence probabilities: one outside [0, 1] (or NaN) is refused, naming the row (exit 2)."""
    if table.num_rows == 0:
        return
    score = np.asarray(table.column("score").to_numpy(zero_copy_only=False), dtype=np.float64)
    bad = np.flatnonzero(~((score >= 0) & (score <= 1)))
    if len(bad):
        i = int(bad[0])
        row = {k: table.column(k)[i].as_py() for k in ("segment_id", "frame", "side")}
        raise PipelineError(
            f"{path}: row {i} (segment {row['segment_id']}, frame {row['frame']}, {row['side']}): score {score[i]} "
            f"is outside [0, 1] ({len(bad)} such row(s)); a score is the presence probability — pass "
            "probabilities (e.g. a sigmoid of logits), not logits or percentages"
        )


def _datasets_setting(settings: dict) -> list[str] | None:
    value = settings.get("datasets")
    if value is None:
        return None
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) and v for v in value):
        raise PipelineError(f"evaluate.datasets must be a list of dataset names or null, got {value!r}")
    return sorted(value)


class EvaluateStage(Stage):
    object_store = True  # its data files go through cache_schema/storage/ (docs/object_storage.md)
    name = "evaluate"
    upstream = ("predict",)
    description = "score predictions with the coverage-aware protocol; write metrics.json and report.md"

    def upstream_for(self, ctx: RunContext) -> tuple[str, ...]:
        return () if _explicit(self.settings(ctx)) else self.upstream

    def config_problems(self, ctx: RunContext, running: frozenset[str]) -> list[str]:
        """Explicit tables given only in part, a malformed `evaluate.compare` or `evaluate.datasets`,
        and (scoring this run's predictions) datasets this run will not hold."""
        try:
            inputs = self._explicit_inputs(ctx) if _explicit(self.settings(ctx)) else None
            wanted = _datasets_setting(self.settings(ctx))
            _compare_tables(self.settings(ctx))
            looking = looking_settings(self.settings(ctx), "evaluate")
            _given_frames(looking)
        except PipelineError as exc:
            return [str(exc)]
        if looking["recording"] and viewer_problem("evaluate"):
            return [viewer_problem("evaluate")]
        if inputs is not None:
            return []
        extracted = (ctx.cfg.get("extract") or {}).get("datasets")
        problem = unknown_datasets("evaluate.datasets", wanted, ctx.cfg, within=extracted)
        if problem:
            return [problem]
        split = self.settings(ctx).get("split") or (ctx.cfg.get("predict") or {}).get("split", "test")
        return split_problems("evaluate.datasets", wanted, str(split), ctx.cfg)

    def output_dir(self, ctx: RunContext) -> Path:
        out = self.settings(ctx).get("output")
        return location(out) if out else ctx.layout.evaluation(ctx.cfg["decoder"]["tap"])

    def _explicit_inputs(self, ctx: RunContext) -> dict:
        """The tables `evaluate.predictions`, `.ground_truth` and `.cameras` name (all three, or an error)."""
        s = self.settings(ctx)
        missing = [k for k in ("ground_truth", "cameras") if not s.get(k)]
        if missing:
            raise PipelineError(
                f"evaluate.predictions is set, so evaluate.{' and evaluate.'.join(missing)} must be too"
            )
        inputs = {
            "ground_truth": location(s["ground_truth"]),
            "predictions": location(s["predictions"]),
            "cameras": location(s["cameras"]),
            "split": s.get("split"),  # null: every segment of evaluate.cameras; e.g. test: only those
            "compare": _compare_tables(s),
            "datasets": _datasets_setting(s),
        }
        if s.get("camera_poses"):
            inputs["camera_poses"] = location(s["camera_poses"])
        elif _store_of(inputs["ground_truth"]) and (inputs["ground_truth"].parent / CAMERA_POSES).exists():
            inputs["camera_poses"] = inputs["ground_truth"].parent / CAMERA_POSES  # a segment store's tables
        return inputs

    def _inputs(self, ctx: RunContext) -> dict:
        """Paths of (ground truth, predictions, cameras), and the split to keep (None: all)."""
        s = self.settings(ctx)
        if _explicit(s):
            return self._explicit_inputs(ctx)
        seg_root = ctx.layout.segments
        inputs = {
            "ground_truth": seg_root / HANDS,
            "cameras": seg_root / CAMERAS,
            "predictions": ctx.layout.predictions(ctx.cfg["decoder"]["tap"]) / preds.HANDS,
            "split": s.get("split") or "test",
            "compare": _compare_tables(s),
            "datasets": _datasets_setting(s),
        }
        if seg.SegmentStore(seg_root).has_camera_poses():  # absent: a store decoded before poses were kept
            inputs["camera_poses"] = seg_root / CAMERA_POSES
        return inputs

    def _provenance(self, inputs: dict) -> dict:
        def digest(path: Path) -> str | None:
            return art.file_sha256(path) if path.exists() else None

        body = {
            "inputs": {k: digest(v) for k, v in inputs.items() if isinstance(v, (Path, ObjectPath))},
            "split": inputs["split"],
            "protocol": "EVALUATION.md v1",  # the protocol's id (hashed): docs/evaluation.md
        }
        if inputs["compare"]:  # only then, so that a plain evaluation keeps its provenance
            body["compare"] = {name: digest(path) for name, path in inputs["compare"].items()}
        if inputs.get("datasets"):  # likewise
            body["datasets"] = inputs["datasets"]
        return body

    def status(self, ctx: RunContext) -> StageStatus:
        out = self.output_dir(ctx)
        try:
            inputs = self._inputs(ctx)
        except PipelineError as exc:
            return StageStatus("missing", 0, 1, str(exc))
        meta_path = out / METRICS_FILE
        if not meta_path.exists():
            return StageStatus("missing", 0, 1, str(out))
        recorded = json.loads(meta_path.read_text()).get("provenance")
        if recorded != art.stable_hash(self._provenance(inputs)):
            return StageStatus("stale", 0, 1, f"{out}: inputs changed since it was written")
        try:
            looking = looking_settings(self.settings(ctx), "evaluate")
        except PipelineError as exc:
            return StageStatus("missing", 0, 1, str(exc))
        wanted = [layout.RECORDING_FILE] if looking["recording"] else []
        if looking["count"] or looking["frames"]:
            wanted.append(f"{layout.QUALITATIVE_DIR}/{layout.CONTACT_SHEET}")
        absent = [name for name in wanted if not (out / name).exists()]
        if absent:
            return StageStatus("partial", 0, 1, f"{out}: no {', '.join(absent)} yet")
        return StageStatus("complete", 1, 1, str(out))

    def run(self, ctx: RunContext, runtime) -> int:
        from vidihand.evaluation.metrics import evaluate_details
        from vidihand.hands.mano import load_hand_models

        s = self.settings(ctx)
        inputs = self._inputs(ctx)
        cameras = tables.read_cameras(inputs["cameras"])
        ground_truth = tables.read_hands(inputs["ground_truth"], cameras=cameras, ground_truth=True)
        predictions = tables.read_hands(inputs["predictions"], cameras=cameras, joints_only_ok=True)
        _check_scores(predictions, inputs["predictions"])
        if inputs["datasets"]:
            cameras = _dataset_filter(cameras, inputs["datasets"], inputs["cameras"])
            ground_truth, predictions = _segments_of(cameras, ground_truth), _segments_of(cameras, predictions)
        if inputs["split"] is not None:
            cameras, ground_truth = _split_filter(cameras, ground_truth, inputs["split"])
            _, predictions = _split_filter(cameras, predictions, inputs["split"])
            if cameras.num_rows == 0:
                raise PipelineError(f"no segment of split {inputs['split']!r} in {inputs['cameras']}")
        folder = hand_model_folder(ctx.cfg)
        models = load_hand_models(folder)
        metrics, details = evaluate_details(ground_truth, predictions, cameras, models)
        # The camera poses' path is among `inputs` (so in the provenance) only where there are poses.
        world = _camera_poses(inputs, cameras)
        _add_world(metrics, details, ground_truth, predictions, cameras, *world)
        # The floor any method must clear: predicting nothing, so that every on-screen hand is a
        # miss charged the canonical placeholder (docs/evaluation.md §4).
        all_miss = evaluate_details(ground_truth, tables.empty_hands_table(), cameras, models)[0]
        # Every output is drawn into a local folder (matplotlib, PNGs, the recording write files); on an
        # object store that is node-local scratch, uploaded whole with metrics.json last, since status
        # takes metrics.json for a finished evaluation. On a disk it is the output folder itself.
        with staged_output(self.output_dir(ctx), last=(METRICS_FILE,), replace=(layout.QUALITATIVE_DIR,)) as out:
            return self._write(
                ctx,
                s,
                inputs,
                cameras,
                ground_truth,
                predictions,
                models,
                folder,
                metrics,
                details,
                all_miss,
                out,
                world,
            )

    def _write(
        self, ctx, s, inputs, cameras, ground_truth, predictions, models, folder, metrics, details, all_miss, out, world
    ) -> int:
        from vidihand.evaluation.metrics import metrics_to_jsonable
        from vidihand.evaluation.report import write_report

        dataset_name = s.get("dataset_name") or ctx.cfg["dataset"].get("name", "")
        per_dataset = _per_dataset(ground_truth, predictions, cameras, models, *world)
        ours = s.get("method_name", "ours")
        compared = self._compared_tables(inputs, cameras, ours)
        where = self.output_dir(ctx)  # `out` is node-local scratch when that is on an object store
        looked = _look(
            ctx, s, inputs, cameras, ground_truth, {ours: predictions, **compared}, details, models, out, where
        )
        write_report(
            out,
            metrics,
            details,
            dataset_name,
            ours,
            int(s.get("timeline_segments", 4)),
            floor=all_miss,
            per_dataset=per_dataset,
            looked=looked,
        )
        body = metrics_to_jsonable(metrics)
        body["reference_all_miss"] = metrics_to_jsonable(all_miss)
        if per_dataset:
            body["datasets"] = {name: _dataset_block(name, block) for name, block in per_dataset.items()}
        body["provenance"] = art.stable_hash(self._provenance(inputs))
        body["hand_model_sha256"] = hand_model_hash(folder)
        art.atomic_write_text(out / METRICS_FILE, json.dumps(body, indent=1))
        print(f"evaluate: {_summary(metrics)} (tp={metrics['tp']} fn={metrics['fn']} fp={metrics['fp']}) -> {where}")
        print(f"evaluate: world frame: {_world_summary(metrics)}")
        print(f"evaluate: all-miss placeholder floor: {_summary(all_miss)}")
        for name, block in per_dataset.items():
            print(f"evaluate: {name}: {_summary(block['metrics'])} (all-miss floor f1={block['floor']['f1']:.4g})")
        for line in looked.get("lines", []):
            print(f"evaluate: {line}")
        if compared:
            self._compare({ours: predictions, **compared}, cameras, ground_truth, models, ours, dataset_name, out)
        return 0

    def _compared_tables(self, inputs: dict, cameras: pa.Table, ours: str) -> dict[str, pa.Table]:
        """{name: table} of `evaluate.compare`, each cut to the split and datasets scored for ours."""
        methods = {}
        for name, path in inputs["compare"].items():
            if name == ours:
                raise PipelineError(f"evaluate.compare.{name}: the name is taken by evaluate.method_name")
            table = tables.read_hands(path, cameras=cameras, joints_only_ok=True)
            _check_scores(table, path)
            methods[name] = _segments_of(cameras, table)
        return methods

    def _compare(self, methods, cameras, ground_truth, models, ours, dataset_name, out) -> None:
        """Our method beside every table of `evaluate.compare` (paper Tabs. main, per-side F1, co-predicted)."""
        from vidihand.evaluation.comparison import compare_methods
        from vidihand.evaluation.metrics import metrics_to_jsonable
        from vidihand.evaluation.report import write_comparison_report

        comparison = compare_methods(ground_truth, methods, cameras, models, reference=ours)
        report = write_comparison_report(out, comparison, dataset_name)
        art.atomic_write_text(out / COMPARISON_FILE, json.dumps(metrics_to_jsonable(comparison), indent=1))
        for pair in comparison["co_predicted"]:
            print(f"evaluate: {pair['a']} vs {pair['b']}: {pair['samples']} co-predicted hand(s)")
        print(f"evaluate: {len(methods)} methods compared -> {report}")


def _given_frames(looking: dict) -> list[tuple[str, int]]:
    """`evaluate.qualitative.frames` as [(segment, frame)] (a malformed entry: PipelineError)."""
    from vidihand.evaluation.frame_choice import parse_frames

    try:
        return parse_frames(looking["frames"], "evaluate.qualitative.frames")
    except ValueError as exc:
        raise PipelineError(str(exc)) from None


def _frames_reader(roots: list[Path], cameras: pa.Table):
    """segment id -> its unpadded frames [T, H, W, 3] from the first segment store of `roots` that holds
    it, or None (no store holds it: its panels are drawn on grey, its recording has no images)."""
    stores = []
    for root in roots:
        if (root / seg.FRAMES).exists() and (root / seg.INDEX).exists() and all(root != r for r, _, _ in stores):
            store = seg.SegmentStore(root)
            stores.append((root, store, store.index()))
    size = {
        r["segment_id"]: (r["height"], r["width"])
        for r in cameras.select(["segment_id", "height", "width"]).to_pylist()
    }

    def frames_of(segment: str):
        h, w = size[segment]
        for _, store, index in stores:
            if segment in index:
                frames = store.read_segment(*index[segment])
                if frames.shape[1] >= h and frames.shape[2] >= w:
                    return frames[:, :h, :w]
        return None

    return frames_of


def _recording_segments(s: dict, cameras: pa.Table, where: Path) -> list[str]:
    """`evaluate.recording_segments` (null: every scored segment, in the cameras' order), checked."""
    scored = cameras.column("segment_id").to_pylist()
    chosen = s.get("recording_segments")
    if chosen is None:
        return scored
    chosen = [chosen] if isinstance(chosen, str) else list(chosen)
    unknown = [c for c in chosen if c not in set(scored)]
    if unknown:
        raise PipelineError(
            f"evaluate.recording_segments names {unknown[:3]}, not among the scored segments of {where} "
            f"(e.g. {scored[:2]})"
        )
    return [str(c) for c in chosen]


def _look(ctx, s, inputs, cameras, ground_truth, methods, details, models, out, where=None) -> dict:
    """The qualitative panels and the 3D recording of this evaluation (docs/evaluation.md, "Looking at
    the hands"); returns what report.md lists: {"panels", "sheet", "rule", "recording", "lines"}."""
    from vidihand.evaluation import frame_choice, inspection
    from vidihand.evaluation.metrics import evaluate_details
    from vidihand.evaluation.qualitative import contact_sheet, write_png

    looking = looking_settings(s, "evaluate")
    given = _given_frames(looking)
    count = len(given) or looking["count"]
    if not count and not looking["recording"]:
        return {}
    names = list(methods)
    every = {names[0]: details}
    for name in names[1:]:  # the compared methods' TP/FN/FP states, for the rule, the captions and errors
        every[name] = evaluate_details(ground_truth, methods[name], cameras, models)[1]
    # The segment store of this run, or (explicit tables) the one the ground truth was taken from.
    roots = [ctx.layout.segments] if not _explicit(s) else [inputs["ground_truth"].parent, ctx.layout.segments]
    frames_of = _frames_reader(roots, cameras)
    faces = {side: m.faces for side, m in models.items()}
    looked: dict = {"lines": []}
    if count:
        try:
            choices = inspection.evaluation_choices(every, looking["count"], given or None)
        except ValueError as exc:
            raise PipelineError(f"{exc}; name frames as SEGMENT:FRAME of {inputs['cameras']}") from None
        reasons = [inspection.choice_reason(c, len(names) > 1, bool(given)) for c in choices]
        panels, entries = [], []
        folder = out / layout.QUALITATIVE_DIR
        for old in folder.glob("*.png") if folder.exists() else []:
            old.unlink()  # panels of an earlier choice of frames
        images = inspection.evaluation_panels(
            ground_truth,
            methods,
            every,
            cameras,
            frames_of,
            faces,
            choices,
            reasons,
            cell_height=looking["cell_height"],
        )
        for k, (choice, reason, image) in enumerate(zip(choices, reasons, images)):
            path = layout.qualitative_panel(out, k + 1, choice.segment_id, choice.frame)
            write_png(path, image)
            panels.append(image)
            entries.append({"segment_id": choice.segment_id, "frame": choice.frame, "reason": reason, "file": path})
        if panels:
            write_png(folder / layout.CONTACT_SHEET, contact_sheet(panels))
        looked.update(
            panels=entries,
            sheet=folder / layout.CONTACT_SHEET if panels else None,
            rule="evaluate.qualitative.frames" if given else frame_choice.EVALUATION_RULE,
        )
        looked["lines"].append(f"{len(entries)} qualitative panel(s) -> {(where or out) / layout.QUALITATIVE_DIR}")
    if looking["recording"]:
        from vidihand.evaluation.recording import ViewerMissing, write_recording

        segment_ids = _recording_segments(s, cameras, inputs["cameras"])
        path = out / layout.RECORDING_FILE
        try:
            written = write_recording(
                path,
                inspection.evaluation_recording(ground_truth, methods, every, cameras, frames_of, segment_ids),
                faces,
                recording_id=art.stable_hash({"evaluation": str(where or out), "segments": segment_ids})[:32],
            )
        except ViewerMissing as exc:
            raise PipelineError(str(exc)) from None
        looked["recording"] = dict(written, file=path)
        mb = written["bytes"] / 1e6
        shown = (where or out) / layout.RECORDING_FILE  # where it ends up (`out` may be node-local scratch)
        looked["lines"].append(f"recording of {written['frames']} frames ({mb:.1f} MB) -> {shown}; open: rerun {shown}")
    return looked


def _store_of(ground_truth) -> bool:
    """Whether a ground-truth table is a segment store's merged hands.parquet (its index beside it)."""
    return ground_truth.name == HANDS and (ground_truth.parent / seg.INDEX).exists()


def _camera_poses(inputs: dict, cameras: pa.Table) -> tuple[pa.Table | None, str]:
    """The `camera_poses` rows of the scored segments, or None and why there are none to read."""
    path = inputs.get("camera_poses")
    if path is None:
        if _store_of(inputs["ground_truth"]):
            return None, (
                f"the segment store {inputs['ground_truth'].parent} keeps no camera poses: it was decoded before "
                "they were stored (rebuild it with stage=decode force=true to score the world frame)"
            )
        return None, "no camera poses given (evaluate.camera_poses: a segment store's camera_poses.parquet)"
    if not path.exists():
        raise PipelineError(f"evaluate.camera_poses={path}: no such file")
    try:
        if path.name == CAMERA_POSES and _store_of(path.parent / HANDS):
            return seg.SegmentStore(path.parent).camera_poses(cameras), ""  # a segment store's, through its API
        return tables.read_camera_poses(path, cameras=cameras), ""
    except tables.TableError as exc:
        raise PipelineError(str(exc)) from None


def _add_world(metrics: dict, details, ground_truth, predictions, cameras, poses, missing: str) -> None:
    """W-MPJPE and WA-MPJPE beside the camera-frame metrics: `w_mpjpe`, `wa_mpjpe` (mm, or None) and
    the `world` block (per side, counts, why a number is absent: vidihand/evaluation/world.py)."""
    from vidihand.evaluation.world import world_metrics

    world = world_metrics(details.samples, ground_truth, predictions, cameras, poses, missing)
    metrics["w_mpjpe"], metrics["wa_mpjpe"], metrics["world"] = world["w_mpjpe"], world["wa_mpjpe"], world


def _world_summary(metrics: dict) -> str:
    world = metrics.get("world") or {}
    if world.get("reason"):
        return f"w_mpjpe=n/a wa_mpjpe=n/a ({world['reason']})"
    return (
        f"w_mpjpe={world['w_mpjpe']:.4g} wa_mpjpe={world['wa_mpjpe']:.4g} mm over {world['hands']} hand(s) in "
        f"{world['windows']} window(s) (segment and side)"
    )


def _per_dataset(
    ground_truth: pa.Table, predictions: pa.Table, cameras: pa.Table, models, poses=None, missing: str = ""
) -> dict:
    """{dataset: {metrics, details, floor}} when the scored segments come from several datasets
    (a `dataset=mix` run), else {}: the paper reports every benchmark on its own (tab:main-comparison)."""
    from vidihand.evaluation.metrics import evaluate_details

    names = sorted(set(cameras.column("dataset").to_pylist()))
    if len(names) < 2:
        return {}
    out = {}
    for name in names:
        cams = cameras.filter(pc.equal(cameras.column("dataset"), name))
        gt = _segments_of(cams, ground_truth)
        pred = _segments_of(cams, predictions)
        metrics, details = evaluate_details(gt, pred, cams, models)
        _add_world(metrics, details, gt, pred, cams, None if poses is None else _segments_of(cams, poses), missing)
        floor = evaluate_details(gt, tables.empty_hands_table(), cams, models)[0]
        out[name] = {"metrics": metrics, "details": details, "floor": floor}
    return out


def _dataset_block(name: str, block: dict) -> dict:
    """One dataset's entry of metrics.json: its metrics and floor, and the paper's rows for it (labelled)."""
    from vidihand.evaluation.metrics import metrics_to_jsonable
    from vidihand.evaluation.published import SOURCE, published_per_side_f1, published_rows

    body = metrics_to_jsonable(block["metrics"])
    body["reference_all_miss"] = metrics_to_jsonable(block["floor"])
    published = published_rows(name)
    if published:
        body["published"] = {"source": SOURCE, "rows": published, "per_side_f1": published_per_side_f1(name)}
    return body


def _summary(metrics: dict) -> str:
    cells = []
    for k in ("facc", "f1", "mpjpe_p", "pa_mpjpe_p", "epe_p", "go_p", "ct_p", "jitter"):
        v = metrics.get(k)
        if k in (metrics.get("unavailable") or {}):
            cells.append(f"{k}=not-available")
            continue
        cells.append(f"{k}={'n/a' if v is None or (isinstance(v, float) and not np.isfinite(v)) else f'{v:.4g}'}")
    return " ".join(cells)


register(EvaluateStage())
