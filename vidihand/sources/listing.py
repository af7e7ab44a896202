"""Which entries of a folder of inputs are videos or frame folders, and why the others are not.

A camera's card (a GoPro's `DCIM/100GOPRO/`, a DJI's `DCIM/100MEDIA/`) holds beside each `.MP4`
its thumbnail (`.THM`, a small JPEG), its low-resolution proxy (`.LRV`, itself an MP4 at ~480p,
or DJI's `.LRF`), and often notes, logs or hidden files of the operating system (`._GX010001.MP4`
from macOS, `.Trashes`). None of them is a video to infer on, so they are skipped and listed
(with the reason) rather than failed. The rule, for the entries of a folder named by the inputs:

- hidden entries (a name starting with "."): skipped;
- a `.json` that is the sidecar of a video or frame folder beside it (`<stem>.json`): neither an
  input nor listed (it is read as that input's intrinsics); any other `.json`: skipped; likewise a
  video's camera trajectory (`<stem>.tum`, `<stem>.trajectory.csv`: vidihand/motion/camera_poses.py);
- a proxy (`.LRV`, `.LRF`) whose full-resolution video is beside it: skipped. GoPro names the
  proxy of `GX010001.MP4` (HERO6 and later, HEVC) or `GH010001.MP4` (H.264) `GL010001.LRV`; older
  cameras and DJI keep the stem (`GOPR0001.LRV`, `DJI_0001.LRF`). A proxy without its video is
  skipped too, and its reason says so (renamed to `.mp4` it is an input: it is an MP4 in all but
  its extension, at the proxy's resolution);
- a file with a video extension: an input, even when it turns out unreadable (then it fails alone,
  named, and the other inputs complete);
- a folder with `.jpg`/`.png` frames: an input; a folder without: skipped;
- anything else (`.THM`, `.txt`, `.WAV`, `.xml`, ...): skipped.

A file or folder named directly in the inputs is always an input: the user asked for it, so a
wrong one fails with the reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from vidihand.motion.camera_poses import SIDECARS_BESIDE
from vidihand.sources.video import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS, images_in

PROXY_EXTENSIONS = {".lrv", ".lrf"}  # GoPro, Insta360 / DJI low-resolution proxies
# GoPro's proxy prefix -> the prefixes of the full-resolution file it stands for
GOPRO_PROXY_PREFIXES = {"GL": ("GX", "GH")}


@dataclass(frozen=True)
class Skipped:
    """An entry of an input folder that is not a video or frame folder, and why."""

    path: Path
    reason: str

    def as_dict(self) -> dict:
        return {"path": str(self.path), "reason": self.reason}


def full_video_of(proxy: Path, videos: dict[str, Path]) -> Path | None:
    """The full-resolution video a proxy stands for, among `videos` ({lower-case stem: path})."""
    stem = proxy.stem
    candidates = [stem] + [p + stem[2:] for p in GOPRO_PROXY_PREFIXES.get(stem[:2].upper(), ())]
    for candidate in candidates:
        if candidate.lower() in videos:
            return videos[candidate.lower()]
    return None


def folder_entries(folder: Path) -> tuple[list[Path], list[Skipped]]:
    """(the inputs among `folder`'s entries, the skipped ones with their reasons), by name."""
    children = sorted(folder.iterdir())
    frame_folders = {c for c in children if c.is_dir() and not c.name.startswith(".") and images_in(c)}
    videos = {
        c.stem.lower(): c
        for c in children
        if c.is_file() and not c.name.startswith(".") and c.suffix.lower() in VIDEO_EXTENSIONS
    }
    stems = set(videos) | {c.name.lower() for c in frame_folders}
    trajectories = {stem + suffix for stem in videos for suffix in SIDECARS_BESIDE}
    found: list[Path] = []
    skipped: list[Skipped] = []
    for child in children:
        ext = child.suffix.lower()
        if child.name.startswith("."):
            skipped.append(Skipped(child, "hidden"))
        elif child.is_dir():
            if child in frame_folders:
                found.append(child)
            else:
                skipped.append(Skipped(child, f"a folder without {'/'.join(sorted(IMAGE_EXTENSIONS))} frames"))
        elif ext == ".json":
            if child.stem.lower() not in stems:
                skipped.append(Skipped(child, "a .json that is no video's intrinsics sidecar"))
        elif child.name.lower() in trajectories:
            continue  # a video's camera trajectory, read with it
        elif ext in VIDEO_EXTENSIONS:
            found.append(child)
        elif ext in PROXY_EXTENSIONS:
            video = full_video_of(child, videos)
            if video is None:
                reason = "a low-resolution proxy without its full video here; rename it to .mp4 to use it"
            else:
                reason = f"the low-resolution proxy of {video.name}"
            skipped.append(Skipped(child, reason))
        elif ext == ".thm":
            skipped.append(Skipped(child, "a camera's thumbnail"))
        else:
            skipped.append(Skipped(child, f"not a video ({ext or 'no extension'})"))
    return found, skipped


def list_inputs(inputs: list[str]) -> tuple[list[Path], list[Skipped]]:
    """Every video file and frame folder named by `inputs` (files, frame folders, folders of
    either: the module's rule), and what the folders held besides."""
    found: list[Path] = []
    skipped: list[Skipped] = []
    for raw in inputs:
        path = Path(raw)
        if path.is_dir() and not images_in(path):
            entries, left = folder_entries(path)
            found += entries
            skipped += left
        else:
            found.append(path)
    return found, skipped
