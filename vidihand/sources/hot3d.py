"""HOT3D-Clips: one webdataset tar per 150-frame clip, read in place with `tarfile`.

Layout (as shipped on the Hugging Face repo `bop-benchmark/hot3d`)::

    <root>/train_aria/clip-001849.tar   (+ train_quest3/, test_aria/, test_quest3/, clip_splits.json …)
        000000.image_214-1.jpg  000000.cameras.json  000000.hands.json  000000.info.json … 000149.*
        __hand_shapes.json__    {"mano": [10 betas shared by both hands], "umetrack": …}

Each clip is one sequence. Frames of the chosen stream (Aria RGB `214-1` by default) are FISHEYE624
images (`vidihand.sources.lenses.Fisheye624`); they are warped to a linear pinhole camera with the
fisheye's focal length (× `focal_scale`), optionally turned upright (90° clockwise, as HOT3D's own
viewer shows them), so the Source contract's "already undistorted" frames come with exact pinhole
intrinsics. Hands: 15 MANO PCA coefficients (smplx `use_pca`, non-flat) and the smplx
`global_orient`/`transl` of the wrist in the world frame, converted to flat-hand rotations and
camera-frame wrist positions (the Source contract) with the per-frame `T_world_from_camera`
(`vidihand.hands.posing`), on the dataset hand models every MANO source shares
(`DatasetHandModels`). The left-hand shapedirs fix HOT3D applies is applied by
`HandModel.from_mano` (same test, scale-free form), to the poses and to the rest wrist J0(β).

Split: HOT3D releases no ground truth for its official test clips, so (paper tex:203, tex:893: "5 %
of the sequences") a seeded `test_fraction` of the labelled *recordings* is our `test` split and the
rest `train` (`split_by=recording`, the default: every clip of a recording on one side, the id read
from `clip_definitions.json` or the clip's `info.json`; a clip without one is split on its own with
a warning); `split_by=clip` draws clips instead. The split of every clip lands in the segment
store's provenance (its `sequences` list).
"""

from __future__ import annotations

import json
import logging
import tarfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from cache_schema.storage import location, on_object_store, open_input
from vidihand.conventions import SIDES
from vidihand.hands.geometry import axis_angle_to_matrix
from vidihand.hands.posing import camera_to_world, pca_to_hand_pose, world_to_camera

from .base import (
    HandAnnotation,
    Intrinsics,
    SequenceInfo,
    Source,
    SourceError,
    sanitize_sequence_name,
    seeded_test_split,
)
from .hand_models import DatasetHandModels
from .lenses import Fisheye624, arctan_projection, fisheye624_undistortion_maps

log = logging.getLogger(__name__)

HAND_SHAPES = "__hand_shapes.json__"
NUM_PCA = 15  # HOT3D's MANO layer: smplx use_pca=True, num_pca_comps=15, flat_hand_mean=False
# Camera-frame rotation that goes with np.rot90(image, k=3) (90° clockwise): pixel (u, v) of an
# H-row image moves to (H-1-v, u), i.e. x' = -y, y' = x, z' = z.
UPRIGHT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


# =========================================================================== cameras


@dataclass(frozen=True)
class OutputCamera:
    """The pinhole camera of the frames this source yields, and its rotation from the fisheye's frame."""

    k: Intrinsics
    width: int
    height: int
    rotation: np.ndarray  # [3, 3] X_out = rotation @ X_fisheye_camera


def output_camera(fisheye: Fisheye624, focal_scale: float, principal_point: str, upright: bool) -> OutputCamera:
    """The linear camera frames are warped to: same size and orientation as the fisheye image, focal
    length f·focal_scale, principal point at the image centre (projectaria's linear calibration,
    ((W−1)/2, (H−1)/2), which gives the paper's c ≈ 239.8 at 480×480) or the fisheye's own."""
    fx, fy = fisheye.fx * focal_scale, fisheye.fy * focal_scale
    if principal_point == "image_center":
        cx, cy = (fisheye.width - 1) / 2.0, (fisheye.height - 1) / 2.0
    elif principal_point == "calibration":
        cx, cy = fisheye.cx, fisheye.cy
    else:
        raise ValueError(f"principal_point must be 'image_center' or 'calibration', got {principal_point!r}")
    if not upright:
        return OutputCamera(Intrinsics(fx, fy, cx, cy), fisheye.width, fisheye.height, np.eye(3))
    # Turning the image 90° clockwise: u' = (H−1) − v, v' = u (see UPRIGHT).
    return OutputCamera(Intrinsics(fy, fx, fisheye.height - 1 - cy, cx), fisheye.height, fisheye.width, UPRIGHT)


def output_rays(out: OutputCamera) -> np.ndarray:
    """[H_out, W_out, 2]: arctan projection of every output pixel's ray, in the fisheye camera's frame."""
    u, v = np.meshgrid(np.arange(out.width, dtype=np.float64), np.arange(out.height, dtype=np.float64))
    rays_out = np.stack([(u - out.k.cx) / out.k.fx, (v - out.k.cy) / out.k.fy, np.ones_like(u)], axis=-1)
    # float32 is ample for the maps (1e-7 rad ≈ 1e-4 px) and halves the per-frame distortion cost.
    return arctan_projection(rays_out @ out.rotation).astype(np.float32)  # row vectors: (Rᵀ r)ᵀ = rᵀ R


def pose_matrix(pose: dict, where: str) -> np.ndarray:
    """HOT3D's {"quaternion_wxyz": [4], "translation_xyz": [3]} → 4×4 (maps the 'from' frame to the 'to' frame)."""
    try:
        w, x, y, z = (float(q) for q in pose["quaternion_wxyz"])
        t = np.array([float(c) for c in pose["translation_xyz"]])
    except (KeyError, TypeError, ValueError) as exc:
        raise SourceError(f"{where}: pose needs quaternion_wxyz [4] and translation_xyz [3] ({exc!r})") from None
    n = np.sqrt(w * w + x * x + y * y + z * z)
    if t.shape != (3,) or not np.isfinite(n) or n < 1e-8 or not np.all(np.isfinite(t)):
        raise SourceError(f"{where}: invalid pose quaternion {[w, x, y, z]} / translation {t.tolist()}")
    w, x, y, z = w / n, x / n, y / n, z / n
    T = np.eye(4)
    T[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    T[:3, 3] = t
    return T


# =========================================================================== the clip tar


class ClipTar:
    """An open clip: its members by name (headers only; data is read on demand)."""

    def __init__(self, path: Path):
        self.path = path
        try:
            # an object: the tar read by ranged requests (headers, then the members asked for)
            self.tar = tarfile.open(fileobj=open_input(path), mode="r") if on_object_store(path) else tarfile.open(path)
            self.members = {m.name.removeprefix("./"): m for m in self.tar.getmembers() if m.isfile()}
        except (tarfile.TarError, OSError, EOFError) as exc:
            raise SourceError(
                f"{path}: not a readable tar ({exc}); the download is truncated or corrupt — download the clip again"
            ) from None

    def close(self) -> None:
        self.tar.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def read(self, name: str) -> bytes:
        member = self.members.get(name)
        if member is None:
            raise SourceError(f"{self.path}: member {name} is missing; the clip is incomplete — download it again")
        try:
            return self.tar.extractfile(member).read()
        except (tarfile.TarError, OSError, EOFError) as exc:
            raise SourceError(
                f"{self.path}: member {name} cannot be read ({exc}); the tar is truncated or "
                "corrupt — download the clip again"
            ) from None

    def json(self, name: str):
        try:
            return json.loads(self.read(name))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise SourceError(
                f"{self.path}: member {name} is not valid JSON ({exc}); the clip is corrupt — download it again"
            ) from None

    def frame_keys(self, field: str) -> list[int]:
        """Frame indices having a member `<frame:06d>.<field>`, sorted."""
        keys = []
        for name in self.members:
            key, _, rest = name.partition(".")
            if rest == field and key.isdigit():
                keys.append(int(key))
        return sorted(keys)


# =========================================================================== the source


CLIP_DEFINITIONS = "clip_definitions.json"  # HOT3D-Clips: clip number -> {sequence_id, device, timestamps}


class Hot3dClipsSource(Source):
    """HOT3D-Clips tars under `root/<subset>/clip-*.tar` (see the module docstring)."""

    @classmethod
    def layout_problems(cls, kwargs: dict) -> list[str]:
        root = kwargs.get("root")
        if not root:
            return ["no data folder given (the HOT3D-Clips download holding train_aria/clip-*.tar)"]
        root = location(root)  # a folder, or a prefix on an object store (list requests)
        if not root.is_dir():
            return [f"{root}: no such folder"]
        subsets = kwargs.get("subsets") or ["train_aria"]
        found = []
        for subset in [subsets] if isinstance(subsets, str) else subsets:
            folder = root / subset
            if not folder.is_dir():
                found.append(f"{folder}: no such subset folder (dataset.kwargs.subsets lists {list(subsets)})")
            elif next(iter(folder.glob("clip-*.tar")), None) is None:
                found.append(f"{folder}: no clip-*.tar (the Hugging Face download's clips)")
        return found

    def __init__(
        self,
        root: str,
        hand_model_path: str,
        subsets: Sequence[str] = ("train_aria",),
        stream: str = "214-1",
        test_fraction: float = 0.05,
        split_seed: int = 0,
        split_by: str = "recording",
        focal_scale: float = 1.0,
        principal_point: str = "image_center",
        upright: bool = True,
        fps: float = 30.0,
        dataset: str = "hot3d",
        clips: Sequence[str] | None = None,
    ):
        if not 0.0 <= float(test_fraction) <= 1.0:
            raise ValueError(f"test_fraction must lie in [0, 1], got {test_fraction}")
        if split_by not in ("clip", "recording"):
            raise ValueError(f"split_by must be 'clip' or 'recording', got {split_by!r}")
        if principal_point not in ("image_center", "calibration"):
            raise ValueError(f"principal_point must be 'image_center' or 'calibration', got {principal_point!r}")
        if not root:
            raise SourceError("HOT3D-Clips: no data folder given; set paths.datasets.hot3d=/path/to/hot3d")
        self.root, self.hand_model_path = location(root), str(hand_model_path)
        self.subsets = [subsets] if isinstance(subsets, str) else list(subsets)
        self.stream, self.test_fraction, self.split_seed = str(stream), float(test_fraction), int(split_seed)
        self.split_by, self.focal_scale, self.principal_point = split_by, float(focal_scale), principal_point
        self.upright, self.fps, self.dataset = bool(upright), float(fps), dataset
        # Optional clip-name filter ("clip-001849"); the seeded split is then drawn among these only.
        self.clips = (
            None if clips is None else {Path(str(c)).stem for c in ([clips] if isinstance(clips, str) else clips)}
        )
        self._models: DatasetHandModels | None = None
        self._maps: dict = {}
        self._definitions: dict | None = None

    def __getstate__(self):  # models and maps are rebuilt where the source lands (a Ray worker)
        return dict(self.__dict__, _models=None, _maps={})

    # ------------------------------------------------------------------ probing

    def sequences(self) -> list[SequenceInfo]:
        if not self.root.is_dir():
            raise SourceError(
                f"{self.root}: HOT3D-Clips root not found; set paths.datasets.hot3d to the folder "
                "holding train_aria/ (the Hugging Face download)"
            )
        infos, groups, ungrouped = [], {}, []
        for subset in self.subsets:
            folder = self.root / subset
            if not folder.is_dir():
                raise SourceError(f"{folder}: no such subset folder; dataset.kwargs.subsets lists {self.subsets}")
            tars = sorted(p for p in folder.glob("clip-*.tar") if self.clips is None or p.stem in self.clips)
            if not tars:
                log.warning("%s: no clip-*.tar files", folder)
            for path in tars:
                info, group = self._probe(path, subset)
                infos.append(info)
                groups[info.sequence] = group
                if self.split_by == "recording" and group == info.sequence and not info.problem:
                    ungrouped.append(path.name)
        if ungrouped:
            log.warning(
                "hot3d: split_by=recording, but no recording id for %d clip(s) (e.g. %s): looked in %s "
                "(key: the clip number) and in each clip's 000000.info.json (key: sequence_id); those clips "
                "are split on their own, as split_by=clip would",
                len(ungrouped),
                ", ".join(ungrouped[:3]),
                self.root / CLIP_DEFINITIONS,
            )
        labelled = [i for i in infos if i.problem or i.extra.get("labelled")]
        test_groups = seeded_test_split([groups[i.sequence] for i in labelled], self.test_fraction, self.split_seed)
        out = []
        for info in infos:
            if not (info.problem or info.extra.get("labelled")):
                split = "unlabelled"  # official test clips: no hands.json, nothing to train or score on
            else:
                split = "test" if groups[info.sequence] in test_groups else "train"
            out.append(replace(info, split=split))
        n_test = sum(i.split == "test" for i in out)
        log.info(
            "hot3d: %d clip(s); test split = %d of %d labelled (seed %d, fraction %.3f, by %s)",
            len(out),
            n_test,
            len(labelled),
            self.split_seed,
            self.test_fraction,
            self.split_by,
        )
        return out

    def _probe(self, path: Path, subset: str) -> tuple[SequenceInfo, str]:
        name = sanitize_sequence_name(f"{subset}/{path.stem}")
        try:
            with ClipTar(path) as clip:
                return self._probe_clip(clip, name)
        except SourceError as exc:
            return SequenceInfo(
                self.dataset, name, "train", 0, 0, 0, self.fps, problem=str(exc), extra={"path": str(path)}
            ), name

    def _probe_clip(self, clip: ClipTar, name: str) -> tuple[SequenceInfo, str]:
        image_field = f"image_{self.stream}.jpg"
        frames = clip.frame_keys(image_field)
        if not frames:
            raise SourceError(
                f"{clip.path}: no *.{image_field} member; is this a clip of stream {self.stream}? "
                "(Aria RGB is 214-1; set dataset.kwargs.stream)"
            )
        if frames != list(range(len(frames))):
            gaps = sorted(set(range(frames[-1] + 1)) - set(frames))[:5]
            raise SourceError(
                f"{clip.path}: frame images are not contiguous (no {image_field} for frame(s) "
                f"{gaps}); the clip is incomplete — download it again"
            )
        for field in ("cameras.json", "hands.json"):
            keys = clip.frame_keys(field)
            if field == "hands.json" and not keys:
                continue  # an official test clip: images and cameras only
            if keys != frames:
                raise SourceError(
                    f"{clip.path}: {len(frames)} frame image(s) but {len(keys)} *.{field} member(s) "
                    f"(frames without one: {sorted(set(frames) - set(keys))[:5]}); video and labels "
                    "must cover the same frames — download the clip again"
                )
        labelled = bool(clip.frame_keys("hands.json"))
        if labelled and HAND_SHAPES not in clip.members:
            raise SourceError(f"{clip.path}: has hands.json but no {HAND_SHAPES} (the clip's MANO betas)")
        calib = self._calibration(clip.json("000000.cameras.json"), f"{clip.path}:000000.cameras.json")
        out = output_camera(
            Fisheye624.from_calibration(calib, f"{clip.path}:000000.cameras.json"),
            self.focal_scale,
            self.principal_point,
            self.upright,
        )
        group = self._recording(clip) if self.split_by == "recording" else None
        group = group or name
        extra = {"path": str(clip.path), "labelled": labelled, "calibration": calib}
        return SequenceInfo(
            self.dataset, name, "train", len(frames), out.width, out.height, self.fps, extra=extra
        ), group

    def _recording(self, clip: ClipTar) -> str | None:
        """The recording a clip was cut from (paper tex:203, tex:893: the test split holds 5% of the
        sequences, so all clips of a recording fall on one side): HOT3D-Clips' `clip_definitions.json`
        at the root ({"1849": {"sequence_id": "P0001_23fa0ee8", ...}}), else the clip's own
        `000000.info.json` `sequence_id`; None when neither names it."""
        if self._definitions is None:
            path = self.root / CLIP_DEFINITIONS
            self._definitions = {}
            if path.is_file():
                try:
                    body = json.loads(path.read_text())
                except (OSError, ValueError) as exc:
                    raise SourceError(f"{path}: not readable JSON ({exc}); download it again or remove it") from None
                if not isinstance(body, dict):
                    raise SourceError(f"{path}: expected an object of clip number -> definition")
                self._definitions = body
        number = clip.path.stem.removeprefix("clip-")
        entry = self._definitions.get(number.lstrip("0") or "0") or self._definitions.get(number)
        if isinstance(entry, dict) and entry.get("sequence_id"):
            return str(entry["sequence_id"])
        info = clip.json("000000.info.json") if "000000.info.json" in clip.members else {}
        if isinstance(info, dict) and info.get("sequence_id"):
            return str(info["sequence_id"])
        return None

    def _calibration(self, cameras, where: str) -> dict:
        try:
            return cameras[self.stream]["calibration"]
        except (KeyError, TypeError):
            streams = sorted(cameras) if isinstance(cameras, dict) else type(cameras).__name__
            raise SourceError(f"{where}: no calibration for stream {self.stream!r} (streams: {streams})") from None

    def _camera_pose(self, cameras, where: str) -> np.ndarray:
        try:
            return pose_matrix(cameras[self.stream]["T_world_from_camera"], where)
        except (KeyError, TypeError):
            raise SourceError(f"{where}: no T_world_from_camera for stream {self.stream!r}") from None

    def _out_from_world(self, clip: ClipTar, t: int, rotation: np.ndarray) -> np.ndarray:
        """[4, 4] world → the yielded frames' camera at frame t: the inverse of the stream's
        `T_world_from_camera`, then the upright turn (`rotation`, identity when not upright)."""
        where = f"{clip.path}:{t:06d}.cameras.json"
        T = np.linalg.inv(self._camera_pose(clip.json(f"{t:06d}.cameras.json"), where))
        out_from_world = np.eye(4)
        out_from_world[:3] = rotation @ T[:3]  # the upright turn, if any, after world→camera
        return out_from_world

    # ------------------------------------------------------------------ frames

    def _output(self, calib: dict, where: str) -> tuple[Fisheye624, OutputCamera]:
        fisheye = Fisheye624.from_calibration(calib, where)
        return fisheye, output_camera(fisheye, self.focal_scale, self.principal_point, self.upright)

    def intrinsics(self, info: SequenceInfo) -> Intrinsics:
        return self._output(info.extra["calibration"], info.extra["path"])[1].k

    def read_frames(self, info: SequenceInfo, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        # Every frame is warped from its own calibration (online calibrations may drift within a
        # clip) into the one pinhole camera of frame 0 that `intrinsics` reports.
        _, out = self._output(info.extra["calibration"], info.extra["path"])
        stop = info.num_frames if stop is None else min(stop, info.num_frames)
        with ClipTar(location(info.extra["path"])) as clip:
            for t in range(start, stop):
                member = f"{t:06d}.image_{self.stream}.jpg"
                image = cv2.imdecode(np.frombuffer(clip.read(member), np.uint8), cv2.IMREAD_COLOR)
                where = f"{clip.path}:{t:06d}.cameras.json"
                fisheye = Fisheye624.from_calibration(
                    self._calibration(clip.json(f"{t:06d}.cameras.json"), where), where
                )
                if image is None:
                    raise SourceError(
                        f"{clip.path}: member {member} is not a decodable JPEG; the clip is corrupt — download it again"
                    )
                if image.shape[:2] != (fisheye.height, fisheye.width):
                    raise SourceError(
                        f"{clip.path}: {member} is {image.shape[1]}x{image.shape[0]} but its "
                        f"calibration says {fisheye.width}x{fisheye.height}"
                    )
                map_x, map_y = self._maps_for(fisheye, out)
                warped = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                yield cv2.cvtColor(warped, cv2.COLOR_BGR2RGB)

    def _maps_for(self, fisheye: Fisheye624, out: OutputCamera):
        # The rays depend on the output camera only (fixed per clip); the distortion on each
        # frame's calibration, which online calibrations may change from frame to frame.
        rays_key = (out.k, out.width, out.height, out.rotation.tobytes())
        if self._maps.get("rays_key") != rays_key:
            self._maps = {"rays_key": rays_key, "rays": output_rays(out)}
        if self._maps.get("fisheye") != fisheye:
            self._maps.update(fisheye=fisheye, maps=fisheye624_undistortion_maps(fisheye, self._maps["rays"]))
        return self._maps["maps"]

    # ------------------------------------------------------------------ hands

    def _hand_models(self) -> DatasetHandModels:
        if self._models is None:
            # HOT3D's layer applies the left-hand shapedirs fix, so its rest wrist J0(β) does too.
            self._models = DatasetHandModels(
                self.hand_model_path, wrist_without_left_fix=False, dataset="HOT3D", need_pca=True
            )
        return self._models

    def read_hands(self, info: SequenceInfo) -> list[HandAnnotation]:
        if not info.extra.get("labelled"):
            return []
        path = location(info.extra["path"])
        rotation = self._output(info.extra["calibration"], str(path))[1].rotation
        with ClipTar(path) as clip:
            betas = self._betas(clip)
            found = {side: ([], [], [], []) for side in SIDES}  # frames, thetas, wrist_xform, out_from_world
            for t in range(info.num_frames):
                hands = clip.json(f"{t:06d}.hands.json")
                out_from_world = None
                for side in SIDES:
                    pose = _mano_pose(hands, side, f"{path}:{t:06d}.hands.json")
                    if pose is None:
                        continue  # hand not annotated in this frame (absent, null, or MANO fit failed)
                    if out_from_world is None:
                        out_from_world = self._out_from_world(clip, t, rotation)
                    for bucket, value in zip(found[side], (t, *pose, out_from_world)):
                        bucket.append(value)
        annotations = []
        for side in SIDES:
            frames, thetas, xforms, transforms = found[side]
            if frames:
                annotations += self._convert(
                    side, frames, np.array(thetas), np.array(xforms), np.array(transforms), betas
                )
        return sorted(annotations, key=lambda a: (a.frame, a.side))

    def read_camera_poses(self, info: SequenceInfo) -> np.ndarray:
        """Every frame's camera-to-world pose: the inverse of the world → camera motion `read_hands`
        carries the MANO fits with (`_out_from_world`), for labelled and unlabelled clips alike. A
        frame whose cameras.json gives no usable `T_world_from_camera` has none (NaN): a labelled
        one fails in `read_hands` anyway, an unlabelled one decodes as it did before poses were kept."""
        path = location(info.extra["path"])
        rotation = self._output(info.extra["calibration"], str(path))[1].rotation
        out_from_world = np.full((info.num_frames, 4, 4), np.nan)
        with ClipTar(path) as clip:
            for t in range(info.num_frames):
                try:
                    out_from_world[t] = self._out_from_world(clip, t, rotation)
                except SourceError:
                    continue
        return camera_to_world(out_from_world[:, :3, :3], out_from_world[:, :3, 3])

    def _betas(self, clip: ClipTar) -> np.ndarray:
        shapes = clip.json(HAND_SHAPES)
        betas = np.asarray(shapes.get("mano") if isinstance(shapes, dict) else None, dtype=np.float64)
        if betas.shape != (10,) or not np.all(np.isfinite(betas)):
            raise SourceError(f'{clip.path}: {HAND_SHAPES} needs "mano": 10 finite betas, found shape {betas.shape}')
        return betas

    def _convert(self, side, frames, thetas, xforms, out_from_world, betas) -> list[HandAnnotation]:
        hands = self._hand_models()
        n = len(frames)
        hand_pose = pca_to_hand_pose(thetas, hands.hands_components[side], hands.hands_mean[side])
        # smplx (global_orient, transl) in the world: it rotates about J0(β) and then adds transl,
        # so the world wrist is J0(β) + transl (not transl).
        wrist_world = hands.rest_wrist(side, betas[None]) + xforms[:, 3:]
        orient, wrist = world_to_camera(
            axis_angle_to_matrix(xforms[:, :3]), wrist_world, out_from_world[:, :3, :3], out_from_world[:, :3, 3]
        )
        joints, vertices = hands.pose(side, orient, hand_pose, np.broadcast_to(betas, (n, 10)), wrist)
        return [
            HandAnnotation(
                frame=int(frames[i]),
                side=side,
                joints3d=joints[i],
                vertices=vertices[i],
                global_orient=orient[i],
                hand_pose=hand_pose[i],
                betas=betas.copy(),
            )
            for i in range(n)
        ]


def _mano_pose(hands, side: str, where: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(thetas [15], wrist_xform [6]) of one side, or None where the frame has no MANO annotation."""
    if not isinstance(hands, dict):
        raise SourceError(f"{where}: expected a JSON object with 'left'/'right', found {type(hands).__name__}")
    hand = hands.get(side)
    pose = hand.get("mano_pose") if isinstance(hand, dict) else None
    if not pose:
        return None
    try:
        thetas = np.asarray(pose["thetas"], dtype=np.float64)
        xform = np.asarray(pose["wrist_xform"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise SourceError(f"{where}: {side} mano_pose needs thetas [15] and wrist_xform [6] ({exc!r})") from None
    if (
        thetas.shape != (NUM_PCA,)
        or xform.shape != (6,)
        or not (np.all(np.isfinite(thetas)) and np.all(np.isfinite(xform)))
    ):
        raise SourceError(
            f"{where}: {side} mano_pose has thetas {thetas.shape} / wrist_xform {xform.shape}, "
            f"expected ({NUM_PCA},) and (6,) finite values"
        )
    return thetas, xform
