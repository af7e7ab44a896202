"""EgoDex: pairs of `N.hdf5` (ARKit joint transforms) and `N.mp4` (1920×1080, 30 fps) per task.

Layout (as the archives unpack)::

    <root>/{part1 … part5, test, extra}/<task_name>/{0.hdf5, 0.mp4, 1.hdf5, 1.mp4, …}
    N.hdf5: /camera/intrinsic (3, 3) — empty (0, 3) in some parts
            /transforms/<joint> (T, 4, 4) world (ARKit origin) poses, 'camera' = camera→world
            /confidences/<joint> (T,) ARKit tracking confidence in [0, 1]

Each episode is one sequence, `<part>/<task>/<N>`. Labels are joints only (no MANO): the 21
OpenPose joints of each hand are the positions of the ARKit joints in `OPENPOSE_JOINTS`, moved to
the camera frame with the inverse of the per-frame camera transform. These segments feed skeleton
overlay targets and are train-only (paper, Stage 1a), whatever archive they come from.

UNCONFIRMED (the official repository could not be read; facts come from third-party code):
the camera frame's axes (Apple-derived projection code divides by +z, i.e. OpenCV-like; set
`camera_axes: arkit` for x right, y up, z backward), the constant intrinsics used when a file's
own are empty, and the joint-name spelling. Each assumption is logged where it is used.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from cache_schema.storage import Location, ObjectPath, fetched, location, open_input
from vidihand.conventions import SIDES

from .base import HandAnnotation, Intrinsics, SequenceInfo, Source, SourceError, sanitize_sequence_name
from .video import probe_video, read_video_frames

log = logging.getLogger(__name__)

# OpenPose hand joint → ARKit (visionOS HandSkeleton) joint, without the side prefix. ARKit's
# "Knuckle" is the MCP joint, "IntermediateBase" the PIP, "IntermediateTip" the DIP; the four
# finger metacarpals (inside the palm) have no OpenPose counterpart and are not used. The thumb's
# Knuckle / IntermediateBase / IntermediateTip are its CMC / MCP / IP joints.
OPENPOSE_JOINTS = (
    "Hand",  # 0 wrist
    "ThumbKnuckle",
    "ThumbIntermediateBase",
    "ThumbIntermediateTip",
    "ThumbTip",  # 1-4
    "IndexFingerKnuckle",
    "IndexFingerIntermediateBase",
    "IndexFingerIntermediateTip",
    "IndexFingerTip",  # 5-8
    "MiddleFingerKnuckle",
    "MiddleFingerIntermediateBase",
    "MiddleFingerIntermediateTip",
    "MiddleFingerTip",  # 9-12
    "RingFingerKnuckle",
    "RingFingerIntermediateBase",
    "RingFingerIntermediateTip",
    "RingFingerTip",  # 13-16
    "LittleFingerKnuckle",
    "LittleFingerIntermediateBase",
    "LittleFingerIntermediateTip",
    "LittleFingerTip",  # 17-20
)
CAMERA = "camera"
# Apple's get_camera_intrinsics(): "always the same" for the 1920×1080 main camera.
DEFAULT_INTRINSICS = (736.6339, 736.6339, 960.0, 540.0)
DEFAULT_SIZE = (1920, 1080)
# camera_axes → rotation from the stored camera frame to OpenCV's (x right, y down, z forward).
CAMERA_AXES = {"opencv": np.eye(3), "arkit": np.diag([1.0, -1.0, -1.0])}


def joint_names(side: str) -> list[str]:
    """The 21 HDF5 dataset names of one hand, in OpenPose order (e.g. 'leftIndexFingerTip')."""
    return [f"{side}{name}" for name in OPENPOSE_JOINTS]


def world_to_camera(points: np.ndarray, camera_to_world: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """World points into the OpenCV camera frame.

    Args:
        points: [T, J, 3] world frame.
        camera_to_world: [T, 4, 4] per-frame camera pose.
        axes: [3, 3] rotation from the pose's camera axes to OpenCV's.

    Returns:
        [T, J, 3] camera frame.
    """
    world_to_cam = np.linalg.inv(camera_to_world)  # X_cam = T_cam⁻¹ X_world
    R = axes @ world_to_cam[:, :3, :3]
    t = world_to_cam[:, :3, 3] @ axes.T
    return np.einsum("tij,tkj->tki", R, points) + t[:, None]


def camera_pose_in_opencv(camera_to_world: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """The per-frame camera pose with OpenCV camera axes: the pose `world_to_camera` inverts, with
    the stored camera axes turned to OpenCV's (X_opencv = axes · X_stored).

    Args:
        camera_to_world: [T, 4, 4] per-frame camera pose (the file's transforms/camera).
        axes: [3, 3] rotation from the pose's camera axes to OpenCV's.

    Returns:
        [T, 4, 4] camera (OpenCV axes) → world.
    """
    turn = np.eye(4)
    turn[:3, :3] = axes.T  # X_stored = axesᵀ · X_opencv
    return np.asarray(camera_to_world, dtype=np.float64) @ turn


def confident_frames(confidence: np.ndarray, threshold: float, min_joints: int) -> np.ndarray:
    """Frames where the wrist and at least `min_joints` joints are tracked.

    ARKit keeps placeholder positions for untracked joints (confidence ≈ 0.003), so a frame whose
    hand is mostly untracked would draw a skeleton in the wrong place: leave it unannotated.

    Args:
        confidence: [T, 21] per-joint confidences.
        threshold: a joint is tracked at confidence ≥ threshold.
        min_joints: tracked joints a frame needs.

    Returns:
        [T] bool.
    """
    tracked = confidence >= threshold
    return tracked[:, 0] & (tracked.sum(1) >= min_joints)


def _h5py():
    try:
        import h5py
    except ImportError:  # pragma: no cover - listed in the project's dependencies
        raise SourceError("EgoDex labels are HDF5 files: install h5py (pip install h5py)") from None
    return h5py


class EgoDexSource(Source):
    """EgoDex episodes under `root/<part>/<task>/` (see the module docstring)."""

    @classmethod
    def layout_problems(cls, kwargs: dict) -> list[str]:
        root = kwargs.get("root")
        if not root:
            return ["no data folder given (the folder holding part1/ … part5/, test/, extra/)"]
        root = location(root)  # a folder, or a prefix on an object store (list requests)
        if not root.is_dir():
            return [f"{root}: no such folder"]
        parts = kwargs.get("parts")
        if parts:
            folders = [root / p for p in ([parts] if isinstance(parts, str) else parts)]
            missing = [str(f) for f in folders if not f.is_dir()]
            if missing:
                return [f"{missing}: no such EgoDex part folder(s) (dataset.kwargs.parts lists {list(parts)})"]
        else:
            folders = [p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")]
        if not any(next(iter(f.glob("*/*.hdf5")), None) is not None for f in folders):
            return [f"{root}: no <part>/<task>/N.hdf5 episode (the archives hold part1/<task>/0.hdf5 + 0.mp4 …)"]
        return []

    def __init__(
        self,
        root: str,
        parts: Sequence[str] | None = None,
        split: str = "train",
        confidence_threshold: float = 0.1,
        min_confident_joints: int = 11,
        camera_axes: str = "opencv",
        dataset: str = "egodex",
        tasks: Sequence[str] | None = None,
    ):
        if camera_axes not in CAMERA_AXES:
            raise ValueError(f"camera_axes must be one of {sorted(CAMERA_AXES)}, got {camera_axes!r}")
        if not 1 <= int(min_confident_joints) <= 21:
            raise ValueError(f"min_confident_joints must lie in 1…21, got {min_confident_joints}")
        if not root:
            raise SourceError("EgoDex: no data folder given; set paths.datasets.egodex=/path/to/egodex")
        self.root = location(root)
        self.parts = None if parts is None else ([parts] if isinstance(parts, str) else list(parts))
        self.tasks = None if tasks is None else set([tasks] if isinstance(tasks, str) else tasks)  # task-name filter
        self.split, self.dataset, self.camera_axes = split, dataset, camera_axes
        self.confidence_threshold, self.min_confident_joints = float(confidence_threshold), int(min_confident_joints)

    # ------------------------------------------------------------------ probing

    def _part_folders(self) -> list[Path]:
        if not self.root.is_dir():
            raise SourceError(
                f"{self.root}: EgoDex root not found; set paths.datasets.egodex to the folder holding "
                "part1/ … test/ (the unpacked archives)"
            )
        if self.parts is None:
            return sorted(p for p in self.root.iterdir() if p.is_dir() and not p.name.startswith("."))
        folders = [self.root / p for p in self.parts]
        missing = [str(f) for f in folders if not f.is_dir()]
        if missing:
            raise SourceError(f"{missing}: no such EgoDex part folder(s); dataset.kwargs.parts lists {self.parts}")
        return folders

    def sequences(self) -> list[SequenceInfo]:
        """Every episode, probed once: a probe (HDF5 datasets, video header and first frame, tens
        of ms) is remembered by the two files' size and mtime in a listing cache (`probe_cache`),
        so planning EgoDex's 338 k files again costs two `stat`s per episode, not two opens."""
        cache = _ProbeCache(self.root)
        infos = []
        for part in self._part_folders():
            for task in sorted(
                p for p in part.iterdir() if p.is_dir() and (self.tasks is None or p.name in self.tasks)
            ):
                stems = {p.stem for p in task.iterdir() if p.suffix in (".hdf5", ".mp4")}
                for stem in sorted(stems, key=lambda s: (not s.isdigit(), int(s) if s.isdigit() else 0, s)):
                    labels, video = task / f"{stem}.hdf5", task / f"{stem}.mp4"
                    name = sanitize_sequence_name(f"{part.name}/{task.name}/{stem}")
                    key = f"{part.name}/{task.name}/{stem}"
                    stamp = _stamp(labels) + _stamp(video)
                    probed = cache.get(key, stamp)
                    if probed is None:
                        probed = self._probe_fields(labels, video)
                        cache.put(key, stamp, probed)
                    infos.append(self._info(name, labels, video, probed))
        cache.save()
        if not infos:
            log.warning("%s: no EgoDex episodes (N.hdf5 + N.mp4) found", self.root)
        return infos

    def _info(self, name: str, labels: Path, video: Path, probed: dict) -> SequenceInfo:
        extra = {"path": str(video), "labels": str(labels)}
        if probed.get("problem"):
            return SequenceInfo(self.dataset, name, self.split, 0, 0, 0, 30.0, problem=probed["problem"], extra=extra)
        return SequenceInfo(
            self.dataset,
            name,
            self.split,
            probed["num_frames"],
            probed["width"],
            probed["height"],
            probed["fps"],
            extra=dict(extra, k=list(probed["k"])),
        )

    def _probe_fields(self, labels: Path, video: Path) -> dict:
        info = self._probe(labels, video, "")
        if info.problem:
            return {"problem": info.problem}
        return {
            "num_frames": info.num_frames,
            "width": info.width,
            "height": info.height,
            "fps": info.fps,
            "k": list(info.extra["k"]),
        }

    def _probe(self, labels: Path, video: Path, name: str) -> SequenceInfo:
        try:
            num_labels, k = self._probe_labels(labels, video)
            count, width, height, fps = self._probe_video(video, labels)
            if count != num_labels:
                raise SourceError(
                    f"{video}: {count} video frame(s) but {labels} has {num_labels} label frame(s); "
                    "video and labels must pair frame by frame — re-download this episode"
                )
            if k is None:
                # UNCONFIRMED: the constant 1920×1080 intrinsics, scaled if the video is another size.
                sx, sy = width / DEFAULT_SIZE[0], height / DEFAULT_SIZE[1]
                fx, fy, cx, cy = DEFAULT_INTRINSICS
                k = (fx * sx, fy * sy, cx * sx, cy * sy)
                log.info(
                    "%s: empty camera/intrinsic; using EgoDex's documented constant K scaled to %dx%d: %s",
                    labels,
                    width,
                    height,
                    [round(v, 4) for v in k],
                )
        except SourceError as exc:
            return SequenceInfo(
                self.dataset,
                name,
                self.split,
                0,
                0,
                0,
                30.0,
                problem=str(exc),
                extra={"path": str(video), "labels": str(labels)},
            )
        return SequenceInfo(
            self.dataset,
            name,
            self.split,
            num_labels,
            width,
            height,
            fps,
            extra={"path": str(video), "labels": str(labels), "k": list(k)},
        )

    def _probe_labels(self, labels: Path, video: Path) -> tuple[int, tuple | None]:
        """(frame count, intrinsics or None where the file's own are empty) after checking every needed dataset."""
        if not labels.is_file():
            raise SourceError(
                f"{labels}: missing (its video {video.name} is there); this episode has no labels — "
                "re-download it or remove the video"
            )
        h5py = _h5py()
        try:
            # an object: h5py reads the datasets it needs by ranged requests, not the whole file
            with h5py.File(open_input(labels) if isinstance(labels, ObjectPath) else labels, "r") as f:
                needed = [CAMERA] + [n for side in SIDES for n in joint_names(side)]
                absent = [n for n in needed if f"transforms/{n}" not in f]
                if absent:
                    raise SourceError(
                        f"{labels}: no transforms/{absent[0]} ({len(absent)} joint dataset(s) missing); "
                        "not an EgoDex label file, or a damaged one"
                    )
                num = f[f"transforms/{CAMERA}"].shape[0]
                for n in needed:
                    if f[f"transforms/{n}"].shape != (num, 4, 4):
                        raise SourceError(
                            f"{labels}: transforms/{n} has shape {f[f'transforms/{n}'].shape}, "
                            f"expected ({num}, 4, 4) like transforms/camera"
                        )
                k = _intrinsics(f.get("camera/intrinsic"), labels)
        except SourceError:
            raise
        except Exception as exc:  # h5py raises OSError for truncated/corrupt files, KeyError for broken links
            raise SourceError(
                f"{labels}: not a readable HDF5 file ({type(exc).__name__}: {exc}); it is truncated "
                "or corrupt — re-download this episode"
            ) from None
        return int(num), k

    def _probe_video(self, video: Path, labels: Path) -> tuple[int, int, int, float]:
        if not video.is_file():
            raise SourceError(f"{video}: missing (its labels {labels.name} are there); re-download this episode")
        count, width, height, fps = probe_video(video, fix="re-download it")
        return count, width, height, fps or 30.0

    # ------------------------------------------------------------------ reading

    def intrinsics(self, info: SequenceInfo) -> Intrinsics:
        return Intrinsics(*(float(v) for v in info.extra["k"]))

    def read_frames(self, info: SequenceInfo, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        yield from read_video_frames(
            location(info.extra["path"]), info.width, info.height, start, stop, fix="re-download it"
        )

    def read_hands(self, info: SequenceInfo) -> list[HandAnnotation]:
        labels = location(info.extra["labels"])
        h5py = _h5py()
        try:  # an object: the episode's file whole on scratch for this read, removed after
            with fetched(labels) as local, h5py.File(local, "r") as f:
                camera_to_world = np.asarray(f[f"transforms/{CAMERA}"], dtype=np.float64)
                sides = {}
                for side in SIDES:
                    names = joint_names(side)
                    positions = np.stack([np.asarray(f[f"transforms/{n}"], np.float64)[:, :3, 3] for n in names], 1)
                    sides[side] = (positions, self._confidence(f, names, len(positions), labels))
        except Exception as exc:
            raise SourceError(
                f"{labels}: cannot read the joint transforms ({type(exc).__name__}: {exc}); the file "
                "is corrupt — re-download this episode"
            ) from None
        if not np.all(np.isfinite(camera_to_world)):
            raise SourceError(f"{labels}: transforms/camera holds non-finite values")
        # Decode asks for this episode's camera poses right after its hands: kept so that an episode
        # on an object store is fetched once, not twice (one episode only: no growth over a worker's life).
        self._last_trajectory = (str(labels), camera_to_world)
        axes = CAMERA_AXES[self.camera_axes]
        out = []
        for side, (positions, confidence) in sides.items():
            joints = world_to_camera(positions, camera_to_world, axes)
            keep = confident_frames(confidence, self.confidence_threshold, self.min_confident_joints)
            keep &= np.isfinite(joints).all(axis=(1, 2))
            if keep.any() and np.mean(joints[keep, 0, 2] <= 0) > 0.5:
                log.warning(
                    "%s: most %s wrists lie behind the camera (z <= 0) with camera_axes=%s; the camera "
                    "frame convention may be the other one (UNCONFIRMED for EgoDex)",
                    labels,
                    side,
                    self.camera_axes,
                )
            out += [HandAnnotation(frame=int(t), side=side, joints3d=joints[t]) for t in np.flatnonzero(keep)]
        return sorted(out, key=lambda a: (a.frame, a.side))

    def read_camera_poses(self, info: SequenceInfo) -> np.ndarray:
        """transforms/camera per frame, with OpenCV camera axes (`camera_pose_in_opencv`): the pose
        whose inverse `read_hands` moves the ARKit joints into the camera frame with."""
        labels = location(info.extra["labels"])
        kept = getattr(self, "_last_trajectory", None)
        if kept is not None and kept[0] == str(labels):
            return camera_pose_in_opencv(kept[1], CAMERA_AXES[self.camera_axes])
        h5py = _h5py()
        try:
            with fetched(labels) as local, h5py.File(local, "r") as f:
                camera_to_world = np.asarray(f[f"transforms/{CAMERA}"], dtype=np.float64)
        except Exception as exc:
            raise SourceError(
                f"{labels}: cannot read transforms/camera ({type(exc).__name__}: {exc}); the file "
                "is corrupt — re-download this episode"
            ) from None
        if not np.all(np.isfinite(camera_to_world)):
            raise SourceError(f"{labels}: transforms/camera holds non-finite values")
        return camera_pose_in_opencv(camera_to_world, CAMERA_AXES[self.camera_axes])

    def _confidence(self, f, names: list[str], num: int, labels: Path) -> np.ndarray:
        """[T, 21] confidences; all ones where the file has none (logged: nothing to filter on)."""
        if not all(f"confidences/{n}" in f for n in names):
            log.info("%s: no confidences for every hand joint; keeping every frame's %s", labels, names[0])
            return np.ones((num, len(names)))
        conf = np.stack([np.asarray(f[f"confidences/{n}"], np.float64).reshape(-1) for n in names], 1)
        if conf.shape[0] != num:
            raise SourceError(f"{labels}: confidences/{names[0]} has {conf.shape[0]} frames, transforms have {num}")
        return conf


def _intrinsics(dataset, labels: Path) -> tuple | None:
    """(fx, fy, cx, cy) from camera/intrinsic, or None where it is absent or empty (shape (0, 3))."""
    if dataset is None:
        return None
    K = np.asarray(dataset, dtype=np.float64)
    if K.size == 0:
        return None
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SourceError(
            f"{labels}: camera/intrinsic is {K.tolist()}, expected a 3x3 pinhole K with positive "
            "focal lengths (or an empty dataset, for which the constant K is used)"
        )
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def _stamp(path: Location) -> list:
    """[size, mtime] of a file, [size, ETag] of an object (one HEAD); [None, None] when missing."""
    try:
        st = path.stat()
    except OSError:
        return [None, None]
    if isinstance(path, ObjectPath):
        return [int(st.size), str(st.version)]
    return [int(st.st_size), int(st.st_mtime_ns)]


PROBE_CACHE_VERSION = 1


class _ProbeCache:
    """Probe results of one EgoDex root, keyed by `part/task/N`, valid while both files keep their
    size and mtime. Kept outside the dataset (which may be read-only) in `$VIDIHAND_CACHE`
    (default `~/.cache/vidihand`), one JSON per dataset root; an unreadable or unwritable cache
    only costs the probes again."""

    def __init__(self, root: Path):
        import hashlib
        import os

        folder = Path(os.environ.get("VIDIHAND_CACHE", Path.home() / ".cache" / "vidihand"))
        digest = hashlib.sha256(str(location(root).resolve()).encode()).hexdigest()[:16]
        self.path = folder / f"egodex-probes-{digest}.json"
        self.entries: dict = {}
        self.changed = False
        try:
            import json

            body = json.loads(self.path.read_text())
            if body.get("version") == PROBE_CACHE_VERSION and isinstance(body.get("entries"), dict):
                self.entries = body["entries"]
        except (OSError, ValueError, AttributeError):
            pass

    def get(self, key: str, stamp: list) -> dict | None:
        hit = self.entries.get(key)
        if hit is None or hit[0] != stamp or None in stamp:
            return None
        return hit[1]

    def put(self, key: str, stamp: list, probed: dict) -> None:
        if None not in stamp:  # a missing file: probed (and reported) every time
            self.entries[key] = [stamp, probed]
            self.changed = True

    def save(self) -> None:
        if not self.changed:
            return
        import json
        import os

        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_name(f".{self.path.name}.tmp{os.getpid()}")
            tmp.write_text(json.dumps({"version": PROBE_CACHE_VERSION, "entries": self.entries}))
            os.replace(tmp, self.path)
        except OSError as exc:
            log.info("%s: cannot save the EgoDex probe cache (%s); the next plan probes again", self.path, exc)
