"""A practitioner's own footage: video files or folders of frames, no labels.

Inputs: any mix of video files (mp4, avi, mov, mkv), folders of JPEG/PNG frames, and folders
holding either. Intrinsics per sequence come from a sidecar JSON (`<video stem>.json` beside a
video, `intrinsics.json` inside a frame folder) holding `fx, fy, cx, cy` at the original
resolution, or else from a configured horizontal field of view (centred principal point).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from cache_schema.storage import on_object_store, open_input

from .base import Intrinsics, SequenceInfo, Source, SourceError, sanitize_sequence_name

VIDEO_EXTENSIONS = {".mp4", ".avi", ".mov", ".mkv"}
IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".png"}
FOLDER_SIDECAR = "intrinsics.json"


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def read_folder_image(image: Path, width: int, height: int) -> np.ndarray:
    """One frame of a frame folder, [H, W, 3] RGB uint8; refused by name when it cannot be read or
    is not the `width` x `height` of the folder's first frame."""
    frame = cv2.imread(str(image), cv2.IMREAD_COLOR)
    if frame is None:
        raise SourceError(f"{image}: unreadable image; replace or remove it")
    if frame.shape[:2] != (height, width):
        raise SourceError(
            f"{image}: is {frame.shape[1]}x{frame.shape[0]}, the folder's first frame is "
            f"{width}x{height}; all frames of a folder must share one size"
        )
    return cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)


def images_in(folder: Path) -> list[Path]:
    """The image files of a frame folder, in natural order (`frame2` before `frame10`)."""
    return sorted(
        (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS), key=_natural_key
    )


class VideoSource(Source):
    def __init__(
        self,
        inputs: Sequence[str] | str,
        dataset: str = "video",
        split: str = "test",
        hfov_deg: float | None = None,
        frames_fps: float = 30.0,
    ):
        self.inputs = [inputs] if isinstance(inputs, (str, Path)) else list(inputs)
        self.dataset = dataset
        self.split = split
        self.hfov_deg = hfov_deg
        self.frames_fps = frames_fps

    # ----------------------------------------------------------------- discovery

    def _candidates(self) -> list[tuple[Path, Path]]:
        """(path, base folder for naming) of every sequence-like input, sorted."""
        found: list[tuple[Path, Path]] = []
        for raw in self.inputs:
            path = Path(raw)
            if path.is_dir():
                if images_in(path):
                    found.append((path, path.parent))
                    continue
                for child in sorted(path.iterdir(), key=_natural_key):
                    if child.name.startswith(".") or child.suffix.lower() == ".json":
                        continue  # hidden files and intrinsics sidecars
                    if child.is_dir():
                        if images_in(child):
                            found.append((child, path))
                        continue
                    found.append((child, path))
            else:
                found.append((path, path.parent))
        return found

    def sequences(self) -> list[SequenceInfo]:
        infos = []
        for path, base in self._candidates():
            raw_name = path.name if path.is_dir() else str(path.relative_to(base).with_suffix(""))
            try:
                name = sanitize_sequence_name(raw_name)
            except ValueError:  # `_.mp4`: this input fails alone, the others go on
                name = f"unnamed-{hashlib.sha256(str(path).encode()).hexdigest()[:8]}"
                infos.append(
                    SequenceInfo(
                        self.dataset,
                        name,
                        self.split,
                        0,
                        0,
                        0,
                        0.0,
                        problem=f"{path}: its name {raw_name!r} has no letter or digit to name a sequence; rename it",
                        extra={"path": str(path)},
                    )
                )
                continue
            infos.append(self._probe(path, name))
        names = [i.sequence for i in infos]
        dupes = {n for n in names if names.count(n) > 1}
        if dupes:
            raise SourceError(f"inputs give several sequences the same name {sorted(dupes)}; rename the files")
        return infos

    def _probe(self, path: Path, name: str) -> SequenceInfo:
        def bad(problem: str) -> SequenceInfo:
            return SequenceInfo(
                self.dataset, name, self.split, 0, 0, 0, 0.0, problem=problem, extra={"path": str(path)}
            )

        if not path.exists():
            return bad(f"{path}: no such file or folder")
        if path.is_dir():
            images = images_in(path)
            first = cv2.imread(str(images[0]), cv2.IMREAD_COLOR)
            if first is None:
                return bad(f"{images[0]}: unreadable image; replace or remove it")
            h, w = first.shape[:2]
            return SequenceInfo(
                self.dataset,
                name,
                self.split,
                len(images),
                w,
                h,
                float(self.frames_fps),
                extra={"path": str(path), "kind": "frames"},
            )
        if path.suffix.lower() not in VIDEO_EXTENSIONS:
            return bad(
                f"{path}: unsupported extension {path.suffix!r}; use a video ({', '.join(sorted(VIDEO_EXTENSIONS))}) "
                "or a folder of .jpg/.png frames"
            )
        try:
            count, w, h, fps = probe_video(path, fix="re-encode it")
        except SourceError as exc:
            return bad(str(exc))
        return SequenceInfo(
            self.dataset, name, self.split, max(count, 1), w, h, fps or 30.0, extra={"path": str(path), "kind": "video"}
        )

    # ----------------------------------------------------------------- reading

    def intrinsics(self, info: SequenceInfo) -> Intrinsics:
        path = Path(info.extra["path"])
        sidecar = path / FOLDER_SIDECAR if path.is_dir() else path.with_suffix(".json")
        if sidecar.exists():
            return read_sidecar(sidecar, info.width, info.height)
        if self.hfov_deg is None:
            raise SourceError(
                f"{path}: no intrinsics — write {sidecar.name} with fx, fy, cx, cy (pixels, original resolution) "
                "beside it, or set dataset.hfov_deg"
            )
        if not 0 < self.hfov_deg < 180:
            raise SourceError(f"dataset.hfov_deg={self.hfov_deg} must be in (0, 180) degrees")
        f = (info.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)
        return Intrinsics(f, f, info.width / 2, info.height / 2)

    def read_frames(self, info: SequenceInfo, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        path = Path(info.extra["path"])
        if info.extra.get("kind") == "frames":
            yield from self._read_image_folder(path, info, start, stop)
        else:
            yield from self._read_video(path, info, start, stop)

    def _read_video(self, path: Path, info: SequenceInfo, start: int, stop: int | None) -> Iterator[np.ndarray]:
        yield from read_video_frames(path, info.width, info.height, start, stop, fix="re-encode it")

    def _read_image_folder(self, path: Path, info: SequenceInfo, start: int, stop: int | None) -> Iterator[np.ndarray]:
        for image_path in images_in(path)[start:stop]:
            yield read_folder_image(image_path, info.width, info.height)


@dataclass(frozen=True)
class VideoHeader:
    """What a video file says about itself, as displayed (rotation metadata applied)."""

    count: int  # frames (the container's count; counted from the packets where it has none)
    width: int  # px, upright
    height: int  # px, upright
    fps: float  # the container's average rate, 0.0 where it has none
    rate: Fraction | None  # the same, exact
    rotation: int  # quarter turns counter-clockwise applied to each decoded frame (0..3)


def _open_video(path: Path, fix: str):
    """(PyAV container, its first video stream); a `SourceError` naming the file otherwise."""
    import av

    try:
        # an object is read by ranged requests through a file object: the header, then the
        # packets asked for, never a copy of the whole video (cache_schema/storage/inputs.py)
        container = av.open(open_input(path) if on_object_store(path) else str(path))
    except (av.error.FFmpegError, OSError, UnicodeDecodeError) as exc:
        raise SourceError(
            f"{path}: cannot be opened as a video (corrupt, truncated or not a video: {exc}); {fix}"
        ) from None
    if not container.streams.video:
        kinds = sorted({s.type for s in container.streams}) or ["none"]
        container.close()
        if "audio" in kinds:
            raise SourceError(
                f"{path}: has no video stream (an audio-only container? streams: {', '.join(kinds)}); "
                f"point the input at a video, or {fix}"
            )
        # No stream, or only an unidentified data stream: what a cut-short mp4 header leaves.
        raise SourceError(
            f"{path}: cannot be opened as a video (no video stream; streams: {', '.join(kinds)}: corrupt, "
            f"truncated or not a video); {fix}"
        )
    stream = container.streams.video[0]
    stream.thread_type = "AUTO"  # frame/slice threads change speed only, never the decoded pixels
    return container, stream


def quarter_turns(rotation: float | None) -> int:
    """Counter-clockwise quarter turns that show a decoded frame upright, from FFmpeg's display
    matrix angle (counter-clockwise degrees; a phone's portrait clip says -90 or 270). Phones
    write quarter turns only; any other angle is rounded to the nearest one."""
    return int(round((rotation or 0.0) / 90.0)) % 4


def _upright(frame, turns: int) -> np.ndarray:
    rgb = frame.to_ndarray(format="rgb24")
    return np.ascontiguousarray(np.rot90(rgb, turns)) if turns else rgb


def decode_video(path: Path, fix: str = "re-encode it", stride: int = 1) -> Iterator[tuple[np.ndarray, float]]:
    """Every `stride`-th frame of a video file, upright, with its presentation time.

    Decoded with PyAV (FFmpeg): frames come out in presentation order, each turned by the
    stream's display matrix (phone videos), its time the container's timestamp in seconds (not
    shifted: a stream whose first frame is at 0.5 s says 0.5), so a variable frame rate keeps
    its real times. A frame without a timestamp gets the previous time plus one nominal frame.

    Yields:
        ([H, W, 3] RGB uint8, time in seconds).
    """
    for _, frame, time_s in decode_frames(path, fix, lambda index, _: index % stride == 0):
        if frame is not None:
            yield frame, time_s


def decode_frames(path: Path, fix: str = "re-encode it", wanted=None) -> Iterator[tuple[int, np.ndarray | None, float]]:
    """Every frame of a video file as (index, upright RGB, time in seconds), as `decode_video`
    decodes them; a frame for which `wanted(index)` is false is decoded (its successors need it)
    but not converted to RGB, and comes as (index, None, time): the cheap way past frames a
    caller does not need (a chunk of a long video skipping to its start). `wanted(index, time)`
    is called once per frame, in order, before that frame is yielded."""
    import av

    container, stream = _open_video(path, fix)
    step = 1.0 / float(stream.average_rate or stream.guessed_rate or 30)
    index, last = 0, None
    try:
        frames = container.decode(stream)
        while True:
            try:
                frame = next(frames)
            except StopIteration:
                break
            except av.error.FFmpegError as exc:
                raise SourceError(
                    f"{path}: decoding failed after {index} frames ({exc}); the file is corrupt or truncated; {fix}"
                ) from None
            time_s = frame.time if frame.time is not None else (0.0 if last is None else last + step)
            last = time_s
            keep = wanted is None or wanted(index, float(time_s))
            yield index, (_upright(frame, quarter_turns(frame.rotation)) if keep else None), float(time_s)
            index += 1
    finally:
        container.close()


def probe_header(path: Path, fix: str) -> VideoHeader:
    """The header of a video file, checked by decoding its first frame.

    Raises `SourceError` naming the file when it does not open, has no video stream or yields
    no frame; `fix` says what to do (e.g. "re-encode it").
    """
    import av

    container, stream = _open_video(path, fix)
    try:
        rate = stream.average_rate or None
        count = int(stream.frames or 0)
        try:
            first = next(container.decode(stream), None)
        except av.error.FFmpegError:
            first = None
        if first is None:
            raise SourceError(f"{path}: has no decodable frames (empty, corrupt or truncated); {fix}")
        turns = quarter_turns(first.rotation)
        width, height = (first.height, first.width) if turns % 2 else (first.width, first.height)
        if count <= 0:  # Matroska and some AVIs carry no count: count the packets (no decoding)
            container.seek(0)
            count = sum(1 for packet in container.demux(stream) if packet.size)
    finally:
        container.close()
    return VideoHeader(count, width, height, float(rate) if rate else 0.0, Fraction(rate) if rate else None, turns)


def probe_video(path: Path, fix: str) -> tuple[int, int, int, float]:
    """(frame count, upright width, upright height, fps or 0.0 when the container has none);
    see `probe_header`."""
    h = probe_header(path, fix)
    return h.count, h.width, h.height, h.fps


def read_video_frames(
    path: Path,
    width: int,
    height: int,
    start: int = 0,
    stop: int | None = None,
    fix: str = "re-encode it",
    stride: int = 1,
) -> Iterator[np.ndarray]:
    """Frames `start … stop-1` of a video file, counting only every `stride`-th container frame.

    Decodes from the start and drops frames before `start`: seeking lands on key frames for
    many codecs, and exact, reproducible frames matter more than the time saved. Stops early
    (yielding fewer frames) where the file ends; a frame of another size is an error. Frames are
    upright and decoded as `decode_video` does (`dataset=video` and `infer` see the same pixels).

    Args:
        path: the video file.
        width: expected (upright) frame width (px).
        height: expected (upright) frame height (px).
        start: first frame (in strided frames).
        stop: one past the last frame; None reads to the end.
        fix: what the error messages tell the user to do.
        stride: container frames per frame (a 30 fps file read at 15 fps: stride 2).

    Yields:
        [height, width, 3] RGB uint8 frames.
    """
    for index, (frame, _) in enumerate(decode_video(path, fix, stride)):
        if stop is not None and index >= stop:
            break
        if index < start:
            continue
        if frame.shape[:2] != (height, width):
            raise SourceError(
                f"{path}: frame {index * stride} is {frame.shape[1]}x{frame.shape[0]}, "
                f"earlier frames are {width}x{height}"
            )
        yield frame


def read_sidecar(path: Path, width: int, height: int) -> Intrinsics:
    """Pinhole intrinsics from a sidecar JSON (fx, fy, cx, cy in pixels of the `width` x `height`
    original); a malformed file is a SourceError naming it."""
    try:
        body = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SourceError(f'{path}: not valid JSON ({exc}); expected {{"fx":…, "fy":…, "cx":…, "cy":…}}') from exc
    if not isinstance(body, dict):
        raise SourceError(f"{path}: expected a JSON object with fx, fy, cx, cy")
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in body]
    if missing:
        raise SourceError(f"{path}: missing {missing}; expected fx, fy, cx, cy in pixels of the original resolution")
    try:
        values = {k: float(body[k]) for k in ("fx", "fy", "cx", "cy")}
    except (TypeError, ValueError):
        raise SourceError(
            f"{path}: fx, fy, cx, cy must be numbers, got {[body[k] for k in ('fx', 'fy', 'cx', 'cy')]}"
        ) from None
    if not all(math.isfinite(v) for v in values.values()):
        raise SourceError(f"{path}: intrinsics must be finite, got {values}")
    if values["fx"] <= 0 or values["fy"] <= 0:
        raise SourceError(f"{path}: focal lengths must be positive, got fx={values['fx']}, fy={values['fy']}")
    if not (0 <= values["cx"] <= width and 0 <= values["cy"] <= height):
        raise SourceError(
            f"{path}: principal point ({values['cx']}, {values['cy']}) lies outside the "
            f"{width}x{height} image; intrinsics must be for the original resolution"
        )
    return Intrinsics(**values)
