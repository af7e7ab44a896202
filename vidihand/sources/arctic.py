"""ARCTIC (Fan et al., CVPR 2023), egocentric view, read from the layout the dataset unpacks to.

    <root>/                          (or <root>/data, <root>/arctic_data/data)
      raw_seqs/<sid>/<seq>.mano.npy         {'right'|'left': rot [F,3], pose [F,45], trans [F,3], shape [10]}
      raw_seqs/<sid>/<seq>.egocam.dist.npy  R_k_cam_np [F,3,3], T_k_cam_np [F,3,1], intrinsics [3,3], dist8 [8]
      images/<sid>/<seq>/<view>/<%05d>.jpg  raw (distorted) frames; view 0 = egocentric
      meta/misc.json                        per subject: ioi_offset, image_size, ...
      splits_json/protocol_<p>.json         {"train": [...], "val": [...], "test": ["<sid>/<seq>", ...]}

What this source does with it (in the conventions of `vidihand.sources.base`):
- Frames: image `i` shows annotation row `vidx = i − ioi_offset` (ARCTIC's own loaders), for the
  `F` rows of the MANO file. With `trim_frames` t > 0 we keep the images ARCTIC's split builder
  keeps, `i ∈ [t, F − t)` ("the first/last 10 may be entirely black"), that have a row
  (`0 ≤ vidx < F`); they must all exist. `trim_frames=0` keeps every labelled frame: images
  `i ∈ [ioi_offset, F + ioi_offset)`, those past image F − 1 as far as the folder holds them (a
  folder of exactly F images ends at F − 1). Our frame t is image `first_image + t`, annotation row
  `frame_offset + t` (`frame_offset = first_image − ioi_offset`), and `decode` numbers segments by
  that row: a segment's `start_frame + frame` is the ARCTIC annotation row of its labels.
- The raw ego frames are distorted (8-coefficient rational model); they are undistorted to the
  pinhole camera with the same K, the space ARCTIC's own 2D/3D ground truth lives in.
- MANO: ARCTIC's layer is smplx with `flat_hand_mean=False` in the *world* frame. Per frame,
  with X_cam = R X_w + T (world → ego camera):
      hand_pose      = rotations of (pose + hands_mean)           (flat-hand relative)
      global_orient  = R · rot(rot_w)
      wrist (transl) = R · (J0(β) + trans_w) + T                  (smplx rotates about J0, so the
                                                                    wrist sits at J0(β) + trans)
  Joints and vertices come from our hand model (root-relative) plus that wrist.
- Splits: the hidden test subject (s03) is absent from the release, so our `test` split is the
  official `val` list; the official `train` list (all − val − test) is our `train`.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from cache_schema.storage import Location, fetched, location
from vidihand.conventions import SIDES
from vidihand.hands.geometry import axis_angle_to_matrix
from vidihand.hands.posing import camera_to_world, world_to_camera
from vidihand.sources.base import HandAnnotation, Intrinsics, SequenceInfo, Source, SourceError
from vidihand.sources.files import load_npy
from vidihand.sources.hand_models import DatasetHandModels
from vidihand.sources.lenses import RationalUndistorter

log = logging.getLogger(__name__)

_SEQ_FILE = re.compile(r"^(?P<seq>[A-Za-z0-9_\-]+)\.mano\.npy$")
_IMAGE = re.compile(r"^(\d+)\.jpg$")


def find_data_dir(root: str | Path) -> Location:
    """The folder holding `raw_seqs/`: `root` itself or where ARCTIC's unpack scripts put it (a
    local folder, or a prefix on an object store: list requests only)."""
    root = location(root)
    for candidate in (root, root / "data", root / "arctic_data" / "data", root / "data" / "arctic_data" / "data"):
        if (candidate / "raw_seqs").is_dir():
            return candidate
    raise SourceError(
        f"{root}: no raw_seqs/ folder here nor under data/ or arctic_data/data/; point "
        "paths.datasets.arctic at the unpacked ARCTIC data folder (the one holding raw_seqs/, images/, meta/)"
    )


# =========================================================================== file readers


def _check_array(path: Path, name: str, value, shapes: tuple) -> np.ndarray:
    """`value` as float64 with one of `shapes` (None = any length on that axis), finite."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SourceError(f"{path}: {name} is not numeric ({type(value).__name__}); re-download the file") from None
    ok = any(arr.ndim == len(s) and all(w is None or w == n for w, n in zip(s, arr.shape)) for s in shapes)
    if not ok:
        raise SourceError(
            f"{path}: {name} has shape {arr.shape}, expected "
            f"{' or '.join(str(tuple('F' if w is None else w for w in s)) for s in shapes)}"
        )
    if not np.isfinite(arr).all():
        raise SourceError(f"{path}: {name} holds NaN/inf values; this sequence cannot be used as ground truth")
    return arr


def read_mano_params(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """`<seq>.mano.npy` → {side: {rot [F,3], pose [F,45], trans [F,3], shape [F,10]}} (float64)."""
    data = load_npy(path, "an ARCTIC MANO parameter file (np.save of a dict)")
    if not isinstance(data, dict) or not all(isinstance(data.get(s), dict) for s in SIDES):
        raise SourceError(
            f"{path}: expected a dict with 'left' and 'right' parameter dicts, found "
            f"{sorted(data) if isinstance(data, dict) else type(data).__name__}"
        )
    out = {}
    for side in SIDES:
        d = data[side]
        missing = [k for k in ("rot", "pose", "trans", "shape") if k not in d]
        if missing:
            raise SourceError(f"{path}: {side} hand lacks {missing} (keys present: {sorted(d)})")
        p = {
            "rot": _check_array(path, f"{side}.rot", d["rot"], ((None, 3),)),
            "pose": _check_array(path, f"{side}.pose", d["pose"], ((None, 45),)),
            "trans": _check_array(path, f"{side}.trans", d["trans"], ((None, 3),)),
        }
        F = len(p["rot"])
        # The code stores one shape per sequence (10,), the docs say per frame (F, 10): take both.
        shape = _check_array(path, f"{side}.shape", d["shape"], ((10,), (F, 10)))
        p["shape"] = np.broadcast_to(shape, (F, 10)) if shape.ndim == 1 else shape
        if len(p["pose"]) != F or len(p["trans"]) != F:
            raise SourceError(
                f"{path}: {side} rot/pose/trans have {F}/{len(p['pose'])}/{len(p['trans'])} frames; they must agree"
            )
        out[side] = p
    if len(out["left"]["rot"]) != len(out["right"]["rot"]):
        raise SourceError(f"{path}: left hand has {len(out['left']['rot'])} frames, right {len(out['right']['rot'])}")
    return out


def read_egocam(path: Path) -> dict[str, np.ndarray]:
    """`<seq>.egocam.dist.npy` → R [F,3,3], T [F,3] (world → ego camera), K [3,3], dist8 [8]."""
    data = load_npy(path, "an ARCTIC egocentric camera file (np.save of a dict)")
    if not isinstance(data, dict):
        raise SourceError(f"{path}: expected a dict, found {type(data).__name__}")
    missing = [k for k in ("R_k_cam_np", "T_k_cam_np", "intrinsics", "dist8") if k not in data]
    if missing:
        raise SourceError(f"{path}: lacks {missing} (keys present: {sorted(data)})")
    R = _check_array(path, "R_k_cam_np", data["R_k_cam_np"], ((None, 3, 3),))
    F = len(R)
    T = _check_array(path, "T_k_cam_np", data["T_k_cam_np"], ((F, 3, 1), (F, 3))).reshape(F, 3)
    # One K / dist8 for all frames (ARCTIC PR #12); per-frame copies are accepted if constant.
    K = _constant(path, "intrinsics", _check_array(path, "intrinsics", data["intrinsics"], ((3, 3), (F, 3, 3))), 2)
    dist = _constant(path, "dist8", _check_array(path, "dist8", data["dist8"], ((8,), (F, 8))), 1)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SourceError(f"{path}: intrinsics have non-positive focal lengths {K[0, 0]}, {K[1, 1]}")
    return {"R": R, "T": T, "K": K, "dist8": dist}


def _constant(path: Path, name: str, arr: np.ndarray, ndim: int) -> np.ndarray:
    if arr.ndim == ndim:
        return arr
    if not np.allclose(arr, arr[:1], rtol=1e-6, atol=1e-9):
        log.warning(
            "%s: %s varies over frames; using frame 0's (our cameras table holds one K per segment)", path, name
        )
    return arr[0]


def image_indices(folder: Path) -> set[int]:
    return {int(m.group(1)) for m in map(_IMAGE.match, (p.name for p in folder.iterdir())) if m}


def read_jpeg(path: Path, width: int, height: int) -> np.ndarray:
    """A raw JPEG as BGR uint8 [height, width, 3]; truncated or odd-sized files are errors."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SourceError(f"{path}: cannot read ({exc.strerror or exc}); re-extract the sequence's image zip") from None
    # libjpeg decodes a truncated file without failing (grey rows at the bottom): check for the
    # end-of-image marker ourselves (some writers pad a few bytes after it).
    if b"\xff\xd9" not in raw[-64:]:
        raise SourceError(f"{path}: truncated JPEG (no end-of-image marker); re-extract the sequence's image zip")
    image = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise SourceError(f"{path}: not a decodable JPEG; re-extract the sequence's image zip")
    if image.shape[:2] != (height, width):
        raise SourceError(
            f"{path}: is {image.shape[1]}x{image.shape[0]}, the sequence's first frame is "
            f"{width}x{height}; all frames of a view must share one size"
        )
    return image


# =========================================================================== the source


class ArcticSource(Source):
    """ARCTIC egocentric sequences with camera-frame MANO ground truth of both hands."""

    dataset = "arctic"

    @classmethod
    def layout_problems(cls, kwargs: dict) -> list[str]:
        root = kwargs.get("root")
        if not root:
            return ["no data folder given (the unpacked data folder holding raw_seqs/, images/, meta/, splits_json/)"]
        if not location(root).is_dir():
            return [f"{root}: no such folder"]
        try:
            data = find_data_dir(root)
        except SourceError as exc:
            return [str(exc)]
        protocol = f"splits_json/protocol_{kwargs.get('protocol', 'p2')}.json"
        wanted = ("images", "meta/misc.json", protocol)
        missing = [rel for rel in wanted if not (data / rel).exists()]
        return [f"{data}: missing {', '.join(missing)} (ARCTIC's unpacked release holds them)"] if missing else []

    def __init__(
        self,
        root: str | None,
        hand_model_path: str,
        protocol: str = "p2",
        view: int = 0,
        fps: float = 30.0,
        trim_frames: int = 10,
        splits: list[str] | None = None,
        subjects: list[str] | None = None,
        wrist_without_left_fix: bool = True,
    ):
        if not root:
            raise SourceError(
                "ARCTIC: no data folder given; set paths.datasets.arctic=/path/to/arctic (the unpacked data "
                "folder holding raw_seqs/, images/, meta/, splits_json/)"
            )
        if int(view) != 0:
            raise SourceError(
                f"ARCTIC: view={view} — only the egocentric view 0 is supported (its camera moves and is "
                "read from <seq>.egocam.dist.npy; the allocentric views 1-8 are not wired up)"
            )
        self.root = str(root)
        self.hand_model_path = str(hand_model_path)
        self.protocol, self.view, self.fps = str(protocol), int(view), float(fps)
        self.trim_frames = int(trim_frames)
        if self.trim_frames < 0:
            raise SourceError(f"ARCTIC: trim_frames={trim_frames} — give 0 (keep every labelled frame) or more")
        self.splits = None if splits is None else [str(s) for s in splits]
        self.subjects = None if subjects is None else [str(s) for s in subjects]
        self.wrist_without_left_fix = bool(wrist_without_left_fix)
        self._cache: dict = {}

    def __getstate__(self):  # models and undistortion maps are rebuilt where the source lands
        return {k: v for k, v in self.__dict__.items() if k != "_cache"} | {"_cache": {}}

    # ----------------------------------------------------------------- discovery

    @property
    def data_dir(self) -> Location:
        if "data_dir" not in self._cache:  # up to four listings on a bucket: found once per process
            self._cache["data_dir"] = find_data_dir(self.root)
        return self._cache["data_dir"]

    def _misc(self) -> dict:
        path = self.data_dir / "meta" / "misc.json"
        if "misc" not in self._cache:
            try:
                self._cache["misc"] = json.loads(path.read_text())
            except FileNotFoundError:
                raise SourceError(f"{path}: missing; unzip ARCTIC's data/meta.zip into {self.data_dir}") from None
            except (OSError, json.JSONDecodeError) as exc:
                raise SourceError(f"{path}: not readable JSON ({exc}); re-extract data/meta.zip") from None
        return self._cache["misc"]

    def _ioi_offset(self, sid: str) -> int:
        entry = self._misc().get(sid) or {}
        if "ioi_offset" not in entry:
            log.warning(
                "ARCTIC %s: meta/misc.json has no ioi_offset for this subject; ASSUMED 0 (images and "
                "MANO frames aligned one to one)",
                sid,
            )
            return 0
        return int(entry["ioi_offset"])

    def _official_splits(self) -> dict[str, set[str]]:
        path = self.data_dir / "splits_json" / f"protocol_{self.protocol}.json"
        try:
            body = json.loads(path.read_text())
            return {k: set(body.get(k, [])) for k in ("train", "val", "test")}
        except FileNotFoundError:
            # UNCONFIRMED fallback: the docs use s05 as the validation subject.
            log.warning(
                "%s: missing; ASSUMED the official val split is subject s05 and the test split "
                "subject s03 (unzip data/splits_json.zip to use the official lists)",
                path,
            )
            return {"train": set(), "val": {"s05/*"}, "test": {"s03/*"}}
        except (OSError, json.JSONDecodeError) as exc:
            raise SourceError(f"{path}: not readable JSON ({exc}); re-extract data/splits_json.zip") from None

    def sequences(self) -> list[SequenceInfo]:
        data = self.data_dir
        official = self._official_splits()

        def listed(name: str, split: str) -> bool:
            return name in official[split] or f"{name.split('/')[0]}/*" in official[split]

        log.info(
            "ARCTIC: fps %.1f (ASSUMED, not stated by the dataset); our test split = official %s val "
            "(test subject hidden); %s; segments numbered by annotation row (image − ioi_offset); view %d "
            "undistorted with dist8 as OpenCV rational [k1,k2,p1,p2,k3,k4,k5,k6]",
            self.fps,
            self.protocol,
            f"images [{self.trim_frames}, F − {self.trim_frames}) kept, as ARCTIC's split builder"
            if self.trim_frames
            else "every labelled frame kept (trim_frames=0)",
            self.view,
        )
        infos = []
        for sid_dir in sorted(p for p in (data / "raw_seqs").iterdir() if p.is_dir()):
            sid = sid_dir.name
            if self.subjects is not None and sid not in self.subjects:
                continue
            for file in sorted(sid_dir.iterdir()):
                m = _SEQ_FILE.match(file.name)
                if not m:
                    continue
                name = f"{sid}/{m.group('seq')}"
                if listed(name, "test"):
                    continue  # no public ground truth
                split = "test" if listed(name, "val") else "train"
                if self.splits is None or split in self.splits:
                    infos.append(self._probe(sid, m.group("seq"), split))
        if not infos:
            raise SourceError(
                f"{data / 'raw_seqs'}: no <seq>.mano.npy files (for subjects {self.subjects}, "
                f"splits {self.splits}); unzip data/raw_seqs.zip there"
            )
        return infos

    def _paths(self, sid: str, seq: str) -> dict[str, Path]:
        data = self.data_dir
        return {
            "mano": data / "raw_seqs" / sid / f"{seq}.mano.npy",
            "egocam": data / "raw_seqs" / sid / f"{seq}.egocam.dist.npy",
            "images": data / "images" / sid / seq / str(self.view),
        }

    def _probe(self, sid: str, seq: str, split: str) -> SequenceInfo:
        paths = self._paths(sid, seq)
        # `path` names the sequence in decode's messages; its frame count is the labels'.
        extra = {"path": str(paths["mano"]), "sid": sid, "seq": seq}

        def bad(problem: str) -> SequenceInfo:
            return SequenceInfo(self.dataset, f"{sid}/{seq}", split, 0, 0, 0, self.fps, problem=problem, extra=extra)

        try:
            mano = read_mano_params(paths["mano"])
            cam = read_egocam(paths["egocam"])
            ioi = self._ioi_offset(sid)
        except SourceError as exc:
            return bad(str(exc))
        F = len(mano["right"]["rot"])
        if len(cam["R"]) != F:
            return bad(
                f"{paths['egocam']}: has {len(cam['R'])} camera frames but {paths['mano'].name} has {F} MANO "
                "frames; the two files of a sequence must cover the same frames (re-extract raw_seqs.zip)"
            )
        # Images [first, stop): ARCTIC's split builder keeps range(trim, F − trim), of which those
        # showing a row (vidx = i − ioi ∈ [0, F)); all of them must exist.
        first, stop = max(self.trim_frames, ioi), min(F - self.trim_frames, F + ioi)
        extra.update(first_image=first, ioi_offset=ioi, mano_frames=F)
        if not paths["images"].is_dir():
            return bad(
                f"{paths['images']}: missing; unzip ARCTIC's images_zips/{sid}/{seq}.zip into "
                f"{self.data_dir / 'images' / sid}"
            )
        present = image_indices(paths["images"])
        missing = [i for i in range(first, stop) if i not in present]
        if missing:
            return bad(
                f"{paths['images']}: {paths['mano'].name} has {F} frames (ioi_offset {ioi}), which need images "
                f"{first:05d}.jpg…{stop - 1:05d}.jpg, but {len(missing)} of them are missing (first "
                f"{missing[0]:05d}.jpg, folder holds {len(present)}); frame counts of images and labels "
                "disagree — re-extract the image zip"
            )
        if self.trim_frames == 0:  # no trim: also the last rows, shown by images past F − 1 if present
            while stop < F + ioi and stop in present:
                stop += 1
        count = max(0, stop - first)
        # Our frame 0 is annotation row first − ioi: decode numbers start_frame (and ids) from it.
        info = dict(split=split, fps=self.fps, frame_offset=first - ioi, extra=extra)
        if count == 0:
            return SequenceInfo(self.dataset, f"{sid}/{seq}", num_frames=0, width=1, height=1, **info)
        try:
            from PIL import Image  # reads only the header

            with fetched(paths["images"] / f"{first:05d}.jpg") as local, Image.open(local) as im:
                width, height = im.size
        except Exception as exc:
            return bad(f"{paths['images'] / f'{first:05d}.jpg'}: unreadable image ({exc}); re-extract the image zip")
        return SequenceInfo(self.dataset, f"{sid}/{seq}", num_frames=count, width=width, height=height, **info)

    # ----------------------------------------------------------------- reading

    def _camera(self, info: SequenceInfo) -> dict:
        """The sequence's egocam file and its undistorter (the last sequence's are kept)."""
        if self._cache.get("camera_of") != info.sequence:
            cam = read_egocam(self._paths(info.extra["sid"], info.extra["seq"])["egocam"])
            cam["undistort"] = RationalUndistorter(cam["K"], cam["dist8"], info.width, info.height)
            self._cache.update(camera_of=info.sequence, camera=cam)
        return self._cache["camera"]

    def intrinsics(self, info: SequenceInfo) -> Intrinsics:
        K = self._camera(info)["K"]
        return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    def read_frames(self, info: SequenceInfo, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        undistort = self._camera(info)["undistort"]
        folder = self._paths(info.extra["sid"], info.extra["seq"])["images"]
        stop = info.num_frames if stop is None else min(stop, info.num_frames)
        for t in range(start, stop):
            image = read_jpeg(folder / f"{info.extra['first_image'] + t:05d}.jpg", info.width, info.height)
            yield cv2.cvtColor(undistort(image), cv2.COLOR_BGR2RGB)

    def read_hands(self, info: SequenceInfo) -> list[HandAnnotation]:
        paths = self._paths(info.extra["sid"], info.extra["seq"])
        mano = read_mano_params(paths["mano"])
        n = info.num_frames
        vidx, R, T = self._world_to_camera(info)
        hands = self._hand_models()
        out: list[HandAnnotation] = []
        for side in SIDES:
            p = {k: v[vidx] for k, v in mano[side].items()}
            hand_pose = axis_angle_to_matrix((p["pose"] + hands.hands_mean[side]).reshape(n, 15, 3))
            wrist_world = hands.rest_wrist(side, p["shape"]) + p["trans"]  # smplx rotates about J0(β)
            orient, wrist = world_to_camera(axis_angle_to_matrix(p["rot"]), wrist_world, R, T)
            joints, vertices = hands.pose(side, orient, hand_pose, p["shape"], wrist)
            for t in range(n):
                out.append(
                    HandAnnotation(
                        frame=t,
                        side=side,
                        joints3d=joints[t],
                        vertices=vertices[t],
                        global_orient=orient[t],
                        hand_pose=hand_pose[t],
                        betas=p["shape"][t].copy(),
                    )
                )
        out.sort(key=lambda a: (a.frame, a.side))
        return out

    def _world_to_camera(self, info: SequenceInfo) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Annotation rows [n] of our frames and their world → ego camera motion R [n, 3, 3], T [n, 3]."""
        cam = self._camera(info)
        vidx = info.frame_offset + np.arange(info.num_frames)  # annotation row of our frame t (image first_image + t)
        return vidx, cam["R"][vidx], cam["T"][vidx]

    def read_camera_poses(self, info: SequenceInfo) -> np.ndarray:
        """The ego camera's pose in ARCTIC's world per frame: the inverse of the egocam file's world →
        camera motion that `read_hands` carries the MANO fits with (undistortion keeps K and the axes)."""
        _, R, T = self._world_to_camera(info)
        return camera_to_world(R, T)

    def _hand_models(self) -> DatasetHandModels:
        if "models" not in self._cache:
            self._cache["models"] = DatasetHandModels(
                self.hand_model_path, self.wrist_without_left_fix, need_hands_mean=True, dataset="ARCTIC"
            )
        return self._cache["models"]
