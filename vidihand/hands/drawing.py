"""Preview drawing for checking dataset annotations by eye: projected skeletons over frames, montages.

These are debug images (the `*_check` tools of `vidihand.sources`), drawn with OpenCV's
anti-aliased lines in their own colours; the overlays the VACE fine-tune learns are
`vidihand.hands.render`'s, which this module does not touch.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vidihand.conventions import HAND_BONES
from vidihand.hands.geometry import project_points

SIDE_COLORS = {"left": (60, 120, 255), "right": (255, 80, 60)}  # RGB


def draw_hands(frame: np.ndarray, hands, K) -> np.ndarray:
    """A copy of the RGB `frame` with each annotation's projected joints and bones drawn on it.

    Args:
        frame: [H, W, 3] RGB uint8.
        hands: HandAnnotation-like objects (`side`, `joints3d` [21, 3] camera frame).
        K: (fx, fy, cx, cy).

    Returns:
        [H, W, 3] RGB uint8.
    """
    out = np.ascontiguousarray(frame).copy()
    thickness = max(1, round(out.shape[0] / 400))
    for hand in hands:
        # Floored at 1 cm, not NaN: a joint behind the camera stays finite and is skipped below.
        uv = project_points(np.asarray(hand.joints3d, np.float64), K)
        color = SIDE_COLORS[hand.side]
        for a, b in HAND_BONES:
            pa, pb = uv[a], uv[b]
            if np.all(np.abs(np.concatenate([pa, pb])) < 1e5):
                cv2.line(
                    out,
                    tuple(int(round(c)) for c in pa),
                    tuple(int(round(c)) for c in pb),
                    color,
                    thickness,
                    cv2.LINE_AA,
                )
        for j, (u, v) in enumerate(uv):
            if abs(u) < 1e5 and abs(v) < 1e5:
                cv2.circle(
                    out, (int(round(u)), int(round(v))), thickness * (3 if j == 0 else 2), color, -1, cv2.LINE_AA
                )
    return out


def save_montage(frames: list[np.ndarray], path: str | Path, max_width: int = 2400) -> Path:
    """RGB frames side by side, scaled to at most `max_width` pixels, written as an image file.

    Args:
        frames: [H, W_i, 3] RGB uint8 frames of one height.
        path: output image; the extension picks the format.
        max_width: width (px) above which the montage is scaled down.

    Returns:
        `path`.
    """
    row = np.concatenate(frames, axis=1)
    if row.shape[1] > max_width:
        scale = max_width / row.shape[1]
        row = cv2.resize(row, (max_width, max(1, round(row.shape[0] * scale))), interpolation=cv2.INTER_AREA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(row, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: OpenCV could not write the image (unknown extension?)")
    return path
