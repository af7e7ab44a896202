"""HOI4D (Liu et al., CVPR 2022): a held-out test set, read from the release's folder trees.

    <root>/
      HOI4D_release/<seq>/align_rgb/image.mp4          RGB video, 1920x1080 at 15 fps
                                                      (also accepted: <root>/<seq>/align_rgb/image.mp4)
      handpose/refinehandpose_right/<seq>/<t>.pickle   {poseCoeff [48], beta [10], trans [3], kps2D [21,2]}
      handpose/refinehandpose_left/<seq>/<t>.pickle    (only some sequences)
      camera_params/<camera>/intrin.npy                3x3 K of that camera (`<camera>` = first part of <seq>)

<seq> is `ZY2021080000<c>/H<h>/C<cls>/N<inst>/S<room>/s<layout>/T<task>`; pickle `<t>` is the
0-based video frame (unpadded, zero-padded names are read too). The fits are manopth with
`flat_hand_mean=True`, no PCA, in the camera frame: global rotation = poseCoeff[:3], the 15 joint
rotations = poseCoeff[3:] (already flat-hand relative, as our hand model wants), and the wrist sits at
J0(β) + trans (manopth rotates about the rest wrist and adds `trans` after). Frames without a
pickle have no ground truth for that hand (the hand is absent or not annotated). Every sequence
goes to the `test` split by default: HOI4D is held out from training (the paper's main tables).
`split=seeded` draws a seeded `test_fraction` of the sequences as `test` and trains on the rest, for
the supplementary in-domain capacity table (tab:hoi4d-train-vs-heldout).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from cache_schema.storage import Location, ObjectPath, location
from vidihand.conventions import SIDES
from vidihand.hands.geometry import axis_angle_to_matrix
from vidihand.sources.base import (
    HandAnnotation,
    Intrinsics,
    SequenceInfo,
    Source,
    SourceError,
    sanitize_sequence_name,
    seeded_test_split,
)
from vidihand.sources.files import load_npy, load_pickle
from vidihand.sources.hand_models import DatasetHandModels
from vidihand.sources.video import probe_video, read_video_frames

log = logging.getLogger(__name__)

_PICKLE = re.compile(r"^(\d+)\.pickle$")
# Where the hand pose trees have been seen (the first that exists wins). The README's names come
# first; `handpose_right_hand` is one user's raw download (EgoVLA #14) — partly UNCONFIRMED.
SPLIT_MODES = ("test", "train", "seeded")  # every sequence test | every sequence train | seeded test share
POSE_DIRS = {
    "right": (
        "handpose/refinehandpose_right",
        "refinehandpose_right",
        "handpose/handpose_right_hand",
        "handpose_right_hand",
    ),
    "left": (
        "handpose/refinehandpose_left",
        "refinehandpose_left",
        "handpose/handpose_left_hand",
        "handpose_left_hand",
    ),
}
VIDEO_DIRS = ("HOI4D_release", ".")
VIDEO_FILE = "align_rgb/image.mp4"


def sequence_folders(folder: Location) -> set[str]:
    """The sequence folders `<camera>/H*/C*/N*/S*/s*/T*` of a hand pose tree, relative to it: a
    glob on disk; on an object store the 7-part prefixes of the objects under it (one listing)."""
    if isinstance(folder, ObjectPath):
        return {"/".join(k.split("/")[:7]) for k in folder.rglob_files() if k.count("/") >= 7}
    return {str(p.relative_to(folder)) for p in folder.glob("*/*/*/*/*/*/*") if p.is_dir()}


def pickle_frames(folder: Path) -> dict[int, Path]:
    """{frame index: path} of the `<t>.pickle` files in a sequence's hand pose folder."""
    if not folder.is_dir():
        return {}
    return {int(m.group(1)): folder / m.group(0) for m in map(_PICKLE.match, (p.name for p in folder.iterdir())) if m}


def read_hand_pickle(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One HOI4D hand pose → (poseCoeff [48], beta [10], trans [3]) float64, validated."""
    data = load_pickle(path, "an HOI4D hand pose pickle")
    if not isinstance(data, dict) or not all(k in data for k in ("poseCoeff", "beta", "trans")):
        raise SourceError(
            f"{path}: expected a dict with poseCoeff, beta, trans; found "
            f"{sorted(data) if isinstance(data, dict) else type(data).__name__}"
        )
    out = []
    for key, size in (("poseCoeff", 48), ("beta", 10), ("trans", 3)):
        try:
            value = np.asarray(data[key], dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise SourceError(f"{path}: {key} is not numeric") from None
        if value.size != size:
            # Some released files carry poseCoeff of shape (1,) (HOI4D-Instructions #19).
            raise SourceError(
                f"{path}: {key} has {value.size} value(s), expected {size} (a damaged HOI4D "
                "annotation); the sequence has no usable ground truth for this frame — leave "
                "the sequence out with dataset.kwargs.exclude"
            )
        if not np.isfinite(value).all():
            raise SourceError(f"{path}: {key} holds NaN/inf values")
        out.append(value)
    return out[0], out[1], out[2]


def read_intrinsics(path: Path) -> np.ndarray:
    K = load_npy(path, "an HOI4D intrinsics file")
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise SourceError(f"{path}: not a numeric 3x3 matrix") from None
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SourceError(f"{path}: expected a 3x3 pinhole K with positive focal lengths, got shape {K.shape}")
    return K


class HOI4DSource(Source):
    """HOI4D sequences with camera-frame MANO ground truth (right hand, and the left where present)."""

    dataset = "hoi4d"

    @classmethod
    def layout_problems(cls, kwargs: dict) -> list[str]:
        root = kwargs.get("root")
        if not root:
            return ["no data folder given (the folder holding HOI4D_release/, handpose/ and camera_params/)"]
        root = location(root)  # a folder, or a prefix on an object store (list requests)
        if not root.is_dir():
            return [f"{root}: no such folder"]
        found = []
        if not any((root / rel).is_dir() for rel in POSE_DIRS["right"] + POSE_DIRS["left"]):
            found.append(f"{root}: no hand pose folder (one of {', '.join(POSE_DIRS['right'])}, or their left twins)")
        if not (root / "camera_params").is_dir():
            found.append(f"{root}: no camera_params/ (the per-camera intrin.npy files)")
        return found

    def __init__(
        self,
        root: str | None,
        hand_model_path: str,
        fps: float = 15.0,
        split: str = "test",
        sequences_file: str | None = None,
        exclude: list[str] | None = None,
        wrist_without_left_fix: bool = True,
        test_fraction: float = 0.2,
        split_seed: int = 0,
    ):
        if not root:
            raise SourceError(
                "HOI4D: no data folder given; set paths.datasets.hoi4d=/path/to/hoi4d (the folder holding "
                "HOI4D_release/, handpose/ and camera_params/)"
            )
        self.root = str(root)
        self.hand_model_path = str(hand_model_path)
        self.fps, self.split = float(fps), str(split)
        if self.split not in SPLIT_MODES:
            raise SourceError(
                f"HOI4D: split={self.split!r}; allowed: {SPLIT_MODES} (test: held out, the paper's main tables; "
                "seeded: a seeded test_fraction of the sequences is test and the rest train, for the in-domain "
                "capacity table)"
            )
        if not 0.0 <= float(test_fraction) <= 1.0:
            raise SourceError(f"HOI4D: test_fraction must lie in [0, 1], got {test_fraction}")
        self.test_fraction, self.split_seed = float(test_fraction), int(split_seed)
        self.sequences_file = None if sequences_file is None else str(sequences_file)
        self.exclude = set(exclude or [])
        self.wrist_without_left_fix = bool(wrist_without_left_fix)
        self._cache: dict = {}

    def __getstate__(self):  # hand models are reloaded where the source lands
        return {k: v for k, v in self.__dict__.items() if k != "_cache"} | {"_cache": {}}

    # ----------------------------------------------------------------- discovery

    def _pose_dir(self, side: str) -> Location | None:
        key = f"pose_dir_{side}"
        if key not in self._cache:  # a listing per candidate on a bucket: looked up once per process
            root = location(self.root)
            self._cache[key] = next((root / rel for rel in POSE_DIRS[side] if (root / rel).is_dir()), None)
        return self._cache[key]

    def _listed(self) -> list[str]:
        """Sequence names: from `sequences_file` (one per line, like the release's release.txt), or
        every sequence folder of the hand pose trees."""
        if self.sequences_file:
            try:
                lines = location(self.sequences_file).read_text().splitlines()
            except OSError as exc:
                raise SourceError(f"{self.sequences_file}: cannot read the sequence list ({exc})") from None
            return sorted({ln.strip().strip("/") for ln in lines if ln.strip() and not ln.startswith("#")})
        names = set()
        for side in SIDES:
            folder = self._pose_dir(side)
            if folder is not None:
                names |= sequence_folders(folder)
        if not names:
            raise SourceError(
                f"{self.root}: no hand pose folders ({', '.join(POSE_DIRS['right'])}) with sequences "
                "<camera>/H*/C*/N*/S*/s*/T*; point paths.datasets.hoi4d at the HOI4D folder holding handpose/"
            )
        return sorted(names)

    def sequences(self) -> list[SequenceInfo]:
        dirs = {side: self._pose_dir(side) for side in SIDES}
        log.info(
            "HOI4D: hand poses from %s; K from camera_params/<camera>/intrin.npy (no distortion, values "
            "UNCONFIRMED); pickle <t> = video frame t at %.0f fps (ASSUMED); left hands posed with the left "
            "MANO file, flat_hand_mean=True like the right (UNCONFIRMED)",
            {s: str(d) if d else None for s, d in dirs.items()},
            self.fps,
        )
        infos = [self._probe(name) for name in self._listed() if name not in self.exclude]
        if self.split != "seeded":
            return infos
        # The in-domain capacity reference (supplementary tab:hoi4d-train-vs-heldout): HOI4D trained on.
        # Drawn by sequence (a sequence's segments never straddle the split), among every listed one.
        test = seeded_test_split([i.sequence for i in infos], self.test_fraction, self.split_seed)
        out = [replace(i, split="test" if i.sequence in test else "train") for i in infos]
        log.info(
            "HOI4D: split=seeded: %d of %d sequences are test (fraction %.3f, seed %d), the rest train",
            len(test),
            len(out),
            self.test_fraction,
            self.split_seed,
        )
        return out

    def _probe(self, name: str) -> SequenceInfo:
        root = location(self.root)
        video = next(
            (root / d / name / VIDEO_FILE for d in VIDEO_DIRS if (root / d / name / VIDEO_FILE).is_file()),
            root / VIDEO_DIRS[0] / name / VIDEO_FILE,
        )
        seq = sanitize_sequence_name(name)
        extra = {"path": str(video), "name": name}

        split = "test" if self.split == "seeded" else self.split  # seeded: drawn in sequences()

        def bad(problem: str) -> SequenceInfo:
            return SequenceInfo(self.dataset, seq, split, 0, 0, 0, self.fps, problem=problem, extra=extra)

        if not video.is_file():
            return bad(f"{video}: missing (the sequence has hand poses but no video); extract HOI4D_release")
        k_path = root / "camera_params" / name.split("/")[0] / "intrin.npy"
        try:
            read_intrinsics(k_path)
        except SourceError as exc:
            return bad(str(exc))
        labels = {side: pickle_frames(d / name) if (d := self._pose_dir(side)) else {} for side in SIDES}
        if not any(labels.values()):
            return bad(
                f"{name}: no hand pose pickles under {', '.join(POSE_DIRS['right'][:1] + POSE_DIRS['left'][:1])}; "
                "HOI4D is a test set, so a sequence without ground truth is of no use — drop it from the list"
            )
        try:
            count, width, height, container_fps = probe_video(video, fix="re-extract it")
        except SourceError as exc:
            return bad(str(exc))
        container_fps = container_fps or self.fps
        # HOI4D's own decoder resamples to 15 fps (ffmpeg fps=15); a faster container keeps every k-th frame.
        ratio = container_fps / self.fps
        stride = max(1, int(round(ratio)))
        if abs(ratio - stride) > 0.05 * stride:
            return bad(
                f"{video}: runs at {container_fps:g} fps, not a whole multiple of the {self.fps:g} fps the hand "
                "poses are indexed at; re-encode it at 15 fps"
            )
        if stride > 1:
            log.warning("%s: %g fps container; ASSUMED pose frame t = video frame %d·t", video, container_fps, stride)
        frames = -(-count // stride)
        last = max((max(v) for v in labels.values() if v), default=-1)
        if last >= frames:
            side = next(s for s in SIDES if labels[s] and max(labels[s]) == last)
            return bad(
                f"{video}: has {frames} frames but {labels[side][last]} labels frame {last}; the video "
                "and its hand poses disagree (frame counts differ) — re-extract both"
            )
        extra.update(stride=stride, camera=name.split("/")[0])
        return SequenceInfo(self.dataset, seq, split, frames, width, height, self.fps, extra=extra)

    # ----------------------------------------------------------------- reading

    def intrinsics(self, info: SequenceInfo) -> Intrinsics:
        K = read_intrinsics(location(self.root) / "camera_params" / info.extra["camera"] / "intrin.npy")
        return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    def read_frames(self, info: SequenceInfo, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        yield from read_video_frames(
            location(info.extra["path"]),
            info.width,
            info.height,
            start,
            stop,
            fix="re-extract it",
            stride=int(info.extra["stride"]),
        )

    def read_hands(self, info: SequenceInfo) -> list[HandAnnotation]:
        name = info.extra["name"]
        out: list[HandAnnotation] = []
        for side in SIDES:
            folder = self._pose_dir(side)
            files = sorted(pickle_frames(folder / name).items()) if folder else []
            files = [(t, p) for t, p in files if t < info.num_frames]
            if not files:
                continue
            pose, beta, trans = (np.stack(a) for a in zip(*(read_hand_pickle(p) for _, p in files)))
            hands = self._hand_models()
            n = len(files)
            orient = axis_angle_to_matrix(pose[:, :3])  # already camera frame
            hand_pose = axis_angle_to_matrix(pose[:, 3:].reshape(n, 15, 3))  # flat_hand_mean=True: as is
            wrist = hands.rest_wrist(side, beta) + trans  # manopth rotates about J0(β), then adds trans
            joints, vertices = hands.pose(side, orient, hand_pose, beta, wrist)
            for i, (t, _) in enumerate(files):
                out.append(
                    HandAnnotation(
                        frame=t,
                        side=side,
                        joints3d=joints[i],
                        vertices=vertices[i],
                        global_orient=orient[i],
                        hand_pose=hand_pose[i],
                        betas=beta[i],
                    )
                )
        out.sort(key=lambda a: (a.frame, a.side))
        return out

    def _hand_models(self) -> DatasetHandModels:
        if "models" not in self._cache:
            self._cache["models"] = DatasetHandModels(
                self.hand_model_path, self.wrist_without_left_fix, dataset="HOI4D"
            )
        return self._cache["models"]
