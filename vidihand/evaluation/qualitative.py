"""Qualitative panels: one frame, a column per method, five rows — the paper's qualitative figures.

Rows (`ROWS`): the projected 2D joints over the frame, the reprojected mesh overlay, and three
novel-viewpoint renderings (`VIEWPOINTS`, Views A–C) of the hands' 3D in the camera frame, aimed at
the middle of the hands, with a floor grid, the camera's frustum and its line of sight to the
reference hands' centroid (the ground truth where there is one) drawn in: a hand can project perfectly and
still sit at the wrong depth or bend the wrong way, and only the 3D views show it.

Viewpoints, in the camera frame (x right, y down, z forward; "up" is −y):
- A, front-left: from beyond the hands, 45° to the wearer's left, 30° up, looking back towards the
  camera. It sees what the camera cannot (palms, the hand behind the other or behind the object)
  and a finger bent the wrong way; it is framed on the hands alone, for detail.
- B, right side: from the camera's right, 15° up. Depth runs left–right across the image (camera
  on the left), so a hand at the wrong depth sits beside the ground truth's place on the grid.
- C, top: straight down, the camera at the bottom and forward pointing up. Depth runs up the
  image, lateral position across it: both translation errors at once.
B and C are framed on the hands *and* the camera, so the camera-to-hand distance is on screen.
Every column of a panel shares one framing, floor and grid, so positions compare across columns.

Everything is drawn with the project's own rasterizer (`vidihand.hands.render`) and OpenCV: no
GPU, no OpenGL. Colours are those of `overlay.mp4` (`vidihand.inference.overlay_frame`): meshes in
`render.SIDE_COLORS`, skeletons in `drawing.SIDE_COLORS` (left blue, right red). A hand a method
misses is not drawn: its slot stays empty, outlined by a dashed box where the ground truth projects.
Which frames get a panel: `vidihand.evaluation.frame_choice`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import SimpleNamespace

import cv2
import numpy as np

from vidihand.hands.drawing import draw_hands
from vidihand.hands.geometry import project_points
from vidihand.hands.render import SIDE_COLORS, clip_to_near, draw_mesh_overlay

# (side, vertices [778, 3], joints [21, 3]) in the camera frame, metres.
Hand = tuple[str, np.ndarray, np.ndarray]

ROWS = ("2D joints", "mesh overlay", "View A", "View B", "View C")
FOV_DEG = 30.0  # the virtual cameras' field of view: narrow, so the views are close to orthographic
BACKGROUND = (248, 248, 246)  # the 3D views' backdrop (RGB)
GRID_COLOR = (200, 200, 196)
CAMERA_COLOR = (30, 30, 30)
SIGHT_COLOR = (150, 150, 150)
MISSED_COLOR = (255, 255, 255)
FRAMING_CLIP_M = 1.0  # hands farther than this from the reference centroid do not widen the framing


@dataclass(frozen=True)
class Viewpoint:
    """A fixed novel viewpoint about the hands' centroid.

    azimuth_deg: about the vertical, from the camera's side (0: the camera's own direction, 90: the
    camera's right, ±180: beyond the hands). elevation_deg: above the horizontal (90: from above).
    include_camera: the framing covers the camera too (the views that show depth).
    """

    name: str
    label: str
    azimuth_deg: float
    elevation_deg: float
    include_camera: bool


VIEWPOINTS = (
    Viewpoint("A", "front-left", -135.0, 30.0, include_camera=False),
    Viewpoint("B", "right side", 90.0, 15.0, include_camera=True),
    Viewpoint("C", "top", 0.0, 90.0, include_camera=True),
)


@dataclass
class PanelColumn:
    """One method's column: its hands (those it predicts present) and what to say under its name.

    missed: sides whose on-screen ground-truth hand this method misses (an empty, outlined slot).
    """

    name: str
    hands: list[Hand]
    caption: str = ""
    missed: tuple[str, ...] = ()


@dataclass(frozen=True)
class ViewCamera:
    """A virtual pinhole: view-frame points are `(p - eye) @ R.T` (rows of R: the view's x, y, z axes)."""

    eye: np.ndarray  # [3] camera frame, m
    R: np.ndarray  # [3, 3]
    K: tuple[float, float, float, float]  # (fx, fy, cx, cy) of the cell


@dataclass
class Scene:
    """What every column of a panel shares in its 3D views: the centroid, the floor and the cameras."""

    centre: np.ndarray  # [3] the reference hands' centroid
    floor_y: float  # the floor plane y = floor_y (y down: just below the lowest hand)
    grid: dict[str, np.ndarray] = field(default_factory=dict)  # view name -> [N, 2, 3] floor segments
    cameras: dict[str, ViewCamera] = field(default_factory=dict)  # view name -> its virtual camera
    glyph: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 3)))  # [10, 2, 3] the real camera


# --------------------------------------------------------------------------- geometry


def scaled_frame(frame: np.ndarray, K, height: int) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """The frame resized to `height` rows and its intrinsics scaled alike.

    In continuous pixel coordinates (no half-pixel shift) scaling the image by s scales u and v by s,
    so fx, fy, cx, cy all scale by s.

    Args:
        frame: [H, W, 3] uint8.
        K: (fx, fy, cx, cy) of `frame`.

    Returns:
        ([height, round(W·s), 3] uint8, the scaled (fx, fy, cx, cy)).
    """
    s = height / frame.shape[0]
    width = max(1, int(round(frame.shape[1] * s)))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    out = cv2.resize(np.ascontiguousarray(frame), (width, height), interpolation=interp)
    fx, fy, cx, cy = (float(k) for k in K)
    return out, (fx * width / frame.shape[1], fy * s, cx * width / frame.shape[1], cy * s)


def view_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """[3] unit vector from the centroid towards the eye, in the camera frame (x right, y down, z forward).

    Azimuth 0 points back at the camera (−z), 90 to the camera's right (+x); elevation lifts it (−y).
    """
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.sin(az) * math.cos(el), -math.sin(el), -math.cos(az) * math.cos(el)])


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """[3, 3] rotation whose rows are the view's x (right), y (down), z (forward) axes in the camera frame.

    The image's up is the world's up (−y), except when looking straight down or up, where it is
    forward (+z), so a top view has the camera at the bottom of the image.
    """
    z = np.asarray(target, np.float64) - np.asarray(eye, np.float64)
    z /= np.linalg.norm(z)
    up = np.array([0.0, -1.0, 0.0]) if abs(z[1]) < 0.99 else np.array([0.0, 0.0, 1.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def to_view(points: np.ndarray, cam: ViewCamera) -> np.ndarray:
    """Camera-frame points [..., 3] → the view camera's frame [..., 3]."""
    return (np.asarray(points, np.float64) - cam.eye) @ cam.R.T


def bounding_sphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre [3], radius): the centre of the points' box and the largest distance from it."""
    lo, hi = points.min(0), points.max(0)
    centre = (lo + hi) / 2
    return centre, float(np.linalg.norm(points - centre, axis=1).max())


def view_camera(centre: np.ndarray, radius: float, view: Viewpoint, width: int, height: int) -> ViewCamera:
    """The virtual camera of `view` that fits the sphere (centre, radius) into a width × height cell.

    The eye is at distance radius / sin(fov / 2) along `view_direction`, so the sphere touches the
    field of view along the cell's shorter side.
    """
    half = math.radians(FOV_DEG) / 2
    eye = centre + view_direction(view.azimuth_deg, view.elevation_deg) * (1.03 * radius / math.sin(half))
    f = (min(width, height) / 2) / math.tan(half)
    return ViewCamera(eye, look_at(eye, centre), (f, f, width / 2, height / 2))


def floor_grid(centre: np.ndarray, radius: float, floor_y: float) -> np.ndarray:
    """[N, 2, 3] segments of a square grid on the plane y = floor_y covering the disc (centre, radius).

    Lines every 5 cm (10 cm when the grid spans more than a metre), on multiples of the spacing in
    the camera frame, so a line passes under the camera.
    """
    spacing = 0.05 if radius <= 0.5 else 0.1
    lo_x, hi_x = (math.floor((centre[0] - radius) / spacing), math.ceil((centre[0] + radius) / spacing))
    lo_z, hi_z = (math.floor((centre[2] - radius) / spacing), math.ceil((centre[2] + radius) / spacing))
    xs, zs = np.arange(lo_x, hi_x + 1) * spacing, np.arange(lo_z, hi_z + 1) * spacing
    along_z = [((x, floor_y, zs[0]), (x, floor_y, zs[-1])) for x in xs]
    along_x = [((xs[0], floor_y, z), (xs[-1], floor_y, z)) for z in zs]
    return np.asarray(along_z + along_x, dtype=np.float64)


def camera_glyph(K, width: int, height: int, depth: float, floor_y: float) -> np.ndarray:
    """[10, 2, 3] segments drawing the real camera: a frustum of its field of view, `depth` metres deep,
    apex at the origin, and a drop line from the camera to the floor (to place it on the grid).

    Args:
        K: (fx, fy, cx, cy) of the frame.
        width: frame columns.
        height: frame rows.
    """
    fx, fy, cx, cy = (float(k) for k in K)
    corners = np.array(
        [
            [(u - cx) / fx * depth, (v - cy) / fy * depth, depth]
            for u, v in ((0, 0), (width, 0), (width, height), (0, height))
        ]
    )
    origin = np.zeros(3)
    rays = [(origin, c) for c in corners]
    rim = [(corners[k], corners[(k + 1) % 4]) for k in range(4)]
    # the top edge's mark: a short line above it, so up and down tell apart
    top = (corners[0] + corners[1]) / 2
    mark = [(top, top + np.array([0.0, -0.25 * depth, 0.0]))]
    drop = [(origin, np.array([0.0, floor_y, 0.0]))]
    return np.asarray([np.stack(s) for s in rays + rim + mark + drop], dtype=np.float64)


def draw_segments(image: np.ndarray, segments: np.ndarray, K, color, thickness: int = 1, near: float = 0.01) -> None:
    """Draw view-frame 3D segments [N, 2, 3] on `image` in place (anti-aliased, clipped to z ≥ near)."""
    shift = 4  # cv2 sub-pixel precision: 1/16 px
    kept = [seg for seg in (clip_to_near(p, q, near) for p, q in segments) if seg is not None]
    # Clipped to z ≥ near, so the floor is only a guard; −0.5 and the fixed point turn continuous
    # coordinates into cv2's integer-centred ones.
    uv = project_points(np.asarray(kept, np.float64).reshape(-1, 2, 3), K, z_floor=near) - 0.5
    for a, b in np.clip(uv, -1e5, 1e5) * (1 << shift):
        cv2.line(
            image,
            (int(round(a[0])), int(round(a[1]))),
            (int(round(b[0])), int(round(b[1]))),
            color,
            thickness,
            cv2.LINE_AA,
            shift,
        )


def projected_box(vertices: np.ndarray, K) -> tuple[float, float, float, float]:
    """(u0, v0, u1, v1): the pixel box of a hand's projected vertices [V, 3] (depth floored at 1 cm)."""
    uv = project_points(np.asarray(vertices, np.float64), K)
    (u0, v0), (u1, v1) = uv.min(0), uv.max(0)
    return float(u0), float(v0), float(u1), float(v1)


# --------------------------------------------------------------------------- the scene of one panel


def panel_scene(reference: Sequence[Hand], others: Sequence[Hand], K, width: int, height: int, cell) -> Scene:
    """The framing, floor and virtual cameras shared by every column of one panel.

    Args:
        reference: the hands the views centre on (the ground truth; ours where there is none).
        others: every other column's hands; they widen the framing (up to `FRAMING_CLIP_M` from the
            reference centroid), so that a hand at the wrong depth is still in view.
        K: (fx, fy, cx, cy) of the frame; width, height: its size (for the camera's frustum).
        cell: (cell width, cell height) in pixels.
    """
    ref = [np.asarray(v, np.float64) for _, v, _ in reference] or [np.asarray(v, np.float64) for _, v, _ in others]
    if not ref:
        ref = [np.array([[0.0, 0.0, 0.5]])]  # no hand anywhere: look at half a metre in front of the camera
    ref_points = np.concatenate(ref)
    centre = ref_points.mean(0)
    extra = [np.asarray(v, np.float64) for _, v, _ in others]
    points = np.concatenate([ref_points, *extra]) if extra else ref_points
    points = points[np.linalg.norm(points - centre, axis=1) <= FRAMING_CLIP_M]
    points = np.concatenate([points, ref_points])
    floor_y = float(points[:, 1].max()) + 0.03
    scene = Scene(centre=centre, floor_y=floor_y)
    cam_depth = 0.06
    for view in VIEWPOINTS:
        framed = np.concatenate([points, np.zeros((1, 3))]) if view.include_camera else points
        mid, radius = bounding_sphere(framed)
        radius = max(radius, 0.08)
        scene.cameras[view.name] = view_camera(mid, radius, view, *cell)
        scene.grid[view.name] = floor_grid(mid, radius * 1.2, floor_y)
    scene.glyph = camera_glyph(K, width, height, cam_depth, floor_y)
    return scene


def render_view(
    hands: Sequence[Hand], faces: Mapping[str, np.ndarray], scene: Scene, view: str, cell, supersample: int = 2
) -> np.ndarray:
    """One column's hands in one virtual view: floor grid, the camera and its line of sight, then the
    shaded meshes (opaque, z-tested against each other; lines behind a hand are hidden by it).

    Drawn at `supersample` times the cell's size and averaged down: the rasterizer samples one point
    per pixel, and at a hand's size in these views its edges would otherwise be jagged.

    Returns:
        [cell height, cell width, 3] uint8.
    """
    width, height = cell
    s = max(1, int(supersample))
    cam = scene.cameras[view]
    fx, fy, cx, cy = cam.K
    K = (fx * s, fy * s, cx * s, cy * s)
    image = np.empty((height * s, width * s, 3), np.uint8)
    image[:] = BACKGROUND
    thick = max(1, int(round(s * height / 240)))
    draw_segments(image, to_view(scene.grid[view], cam), K, GRID_COLOR, thick)
    sight = np.stack([np.zeros(3), scene.centre])[None]
    draw_segments(image, to_view(sight, cam), K, SIGHT_COLOR, thick)
    draw_segments(image, to_view(scene.glyph, cam), K, CAMERA_COLOR, thick)
    if hands:
        image = draw_mesh_overlay(image, [(side, to_view(v, cam)) for side, v, _ in hands], faces, K, alpha=1.0)
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA) if s > 1 else image


def joints_cell(frame: np.ndarray, K, hands: Sequence[Hand]) -> np.ndarray:
    """Row 1: the hands' projected joints and bones over the frame (overlay.mp4's skeleton colours)."""
    return draw_hands(frame, [SimpleNamespace(side=side, joints3d=j) for side, _, j in hands], K)


def mesh_cell(frame: np.ndarray, K, hands: Sequence[Hand], faces: Mapping[str, np.ndarray]) -> np.ndarray:
    """Row 2: the hands' shaded meshes reprojected over the frame (overlay.mp4's mesh colours)."""
    return draw_mesh_overlay(frame, [(side, v) for side, v, _ in hands], faces, K)


def draw_missed(image: np.ndarray, box, label: str = "missed") -> None:
    """An empty slot: a dashed box (white on black, visible on any frame) where the ground-truth hand
    projects, and a label inside it, drawn in place."""
    h, w = image.shape[:2]
    u0, v0, u1, v1 = (int(round(c)) for c in box)
    u0, u1 = max(0, min(u0, w - 1)), max(0, min(u1, w - 1))
    v0, v1 = max(0, min(v0, h - 1)), max(0, min(v1, h - 1))
    dash = max(3, h // 50)
    for color, thickness in (((0, 0, 0), 3), (MISSED_COLOR, 1)):
        for a in range(u0, u1, 2 * dash):
            for y in (v0, v1):
                cv2.line(image, (a, y), (min(a + dash, u1), y), color, thickness, cv2.LINE_8)
        for a in range(v0, v1, 2 * dash):
            for x in (u0, u1):
                cv2.line(image, (x, a), (x, min(a + dash, v1)), color, thickness, cv2.LINE_8)
    scale = 0.4 * h / 240
    _text(image, label, (u0 + 4, min(v0 + int(18 * scale) + 4, h - 2)), scale, MISSED_COLOR, outline=True)


# --------------------------------------------------------------------------- the panel


def _text(image, text, org, scale, color, thickness=1, outline=False) -> None:
    scale = max(scale, 0.3)
    if outline:
        cv2.putText(image, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thickness + 2, cv2.LINE_AA)
    cv2.putText(image, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, thickness, cv2.LINE_AA)


def _wrap(text: str, width: int, scale: float) -> list[str]:
    """`text` broken at spaces into lines that fit `width` pixels at `scale` (a word too long is cut)."""
    lines, line = [], ""
    for word in text.split(" "):
        candidate = f"{line} {word}".strip()
        if line and cv2.getTextSize(candidate, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > width:
            lines.append(_fit(line, width, scale))
            line = word
        else:
            line = candidate
    return lines + ([_fit(line, width, scale)] if line else [])


def _fit(text: str, width: int, scale: float) -> str:
    """`text`, or as much of it as fits `width` pixels at `scale` followed by "..."."""

    def fits(t: str) -> bool:
        return cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] <= width

    if fits(text):
        return text
    while text and not fits(text + ".."):
        text = text[:-1]
    return text + ".."


def row_labels() -> list[tuple[str, str]]:
    """(title, subtitle) of the five rows, top to bottom."""
    views = [(f"View {v.name}", v.label) for v in VIEWPOINTS]
    return [("2D joints", "projected"), ("mesh", "overlay"), *views]


@dataclass
class PanelCells:
    """The cells of one panel before they are laid out: cells[column][row], each [ch, cw, 3] uint8.

    K: the (fx, fy, cx, cy) the 2D rows were drawn with (the frame's, scaled to the cell);
    scene: the 3D views' shared framing and cameras.
    """

    cells: list[list[np.ndarray]]
    K: tuple[float, float, float, float]
    scene: Scene


def panel_cells(
    frame: np.ndarray | None,
    K,
    size: tuple[int, int],
    columns: Sequence[PanelColumn],
    faces: Mapping[str, np.ndarray],
    reference: int | None = 0,
    cell_height: int = 240,
) -> PanelCells:
    """Every cell of one panel (arguments as `qualitative_panel`): per column, the 2D joints and mesh
    overlay over the frame (a missed side outlined where the reference hand projects), then Views A–C."""
    W, H = int(size[0]), int(size[1])
    if frame is None:
        frame = np.full((H, W, 3), 96, np.uint8)
        _text(frame, "no frame stored", (4, 14), 0.4 * H / 240, (230, 230, 230))
    small, Ks = scaled_frame(frame, K, cell_height)
    ch, cw = small.shape[:2]
    ref_hands = columns[reference].hands if reference is not None else []
    others = [h for i, c in enumerate(columns) if i != reference for h in c.hands]
    scene = panel_scene(ref_hands, others, K, W, H, (cw, ch))
    ref_by_side = {side: v for side, v, _ in ref_hands}
    grid = []
    for column in columns:
        cells = [joints_cell(small, Ks, column.hands), mesh_cell(small, Ks, column.hands, faces)]
        for side in column.missed:
            if side in ref_by_side:
                for cell in cells:
                    draw_missed(cell, projected_box(ref_by_side[side], Ks), f"{side} missed")
        cells += [render_view(column.hands, faces, scene, v.name, (cw, ch)) for v in VIEWPOINTS]
        grid.append(cells)
    return PanelCells(grid, Ks, scene)


def qualitative_panel(
    frame: np.ndarray | None,
    K,
    size: tuple[int, int],
    columns: Sequence[PanelColumn],
    faces: Mapping[str, np.ndarray],
    title: str = "",
    reference: int | None = 0,
    cell_height: int = 240,
) -> np.ndarray:
    """The five-row, one-column-per-method panel of one frame, with its title, column names and
    captions, row labels and the side legend.

    Args:
        frame: [H, W, 3] uint8 unpadded frame, or None (a grey canvas of `size`).
        K: (fx, fy, cx, cy) of `frame`.
        size: (W, H) of the frame.
        columns: the methods, left to right (the ground truth first where there is one).
        faces: {side: [F, 3]} MANO faces.
        title: the line(s) above the panel (what frame this is, why it was chosen).
        reference: index of the column the 3D views centre on and whose hands outline a missed slot
            (the ground truth), or None (infer: the views centre on the first column's hands).
        cell_height: rows of one cell; the width follows the frame's aspect.

    Returns:
        [H_panel, W_panel, 3] uint8 RGB.
    """
    grid_rows = panel_cells(frame, K, size, columns, faces, reference, cell_height).cells
    ch, cw = grid_rows[0][0].shape[:2]
    gap = max(2, ch // 80)
    scale = 0.45 * ch / 240
    line_h = int(round(26 * scale / 0.45 * 0.9))
    label_w = int(round(0.55 * ch))
    header_h = int(round(0.2 * ch))
    n = len(columns)
    out_w = label_w + n * cw + (n + 1) * gap
    title_lines = _wrap(title, out_w - 12, scale) if title else []
    title_h = len(title_lines) * line_h + (line_h // 2 if title_lines else 0)
    out_h = title_h + header_h + len(ROWS) * ch + (len(ROWS) + 1) * gap
    panel = np.full((out_h, out_w, 3), 255, np.uint8)
    for k, line in enumerate(title_lines):
        _text(panel, line, (6, (k + 1) * line_h), scale, (0, 0, 0))
    # the side legend, in the header row's empty corner above the row labels
    _text(panel, "left", (4, title_h + int(header_h * 0.45)), scale, SIDE_COLORS["left"], 2)
    _text(panel, "right", (4, title_h + int(header_h * 0.88)), scale, SIDE_COLORS["right"], 2)
    for i, column in enumerate(columns):
        x0 = label_w + gap + i * (cw + gap)
        _text(panel, _fit(column.name, cw - 4, scale), (x0 + 2, title_h + int(header_h * 0.45)), scale, (0, 0, 0), 1)
        caption = _fit(column.caption, cw - 4, 0.85 * scale)
        _text(panel, caption, (x0 + 2, title_h + int(header_h * 0.88)), 0.85 * scale, (90, 90, 90))
        for r, cell in enumerate(grid_rows[i]):
            y0 = title_h + header_h + gap + r * (ch + gap)
            panel[y0 : y0 + ch, x0 : x0 + cw] = cell
    for r, (name, sub) in enumerate(row_labels()):
        y0 = title_h + header_h + gap + r * (ch + gap)
        _text(panel, _fit(name, label_w - 6, scale), (4, y0 + ch // 2 - 2), scale, (0, 0, 0), 1)
        _text(panel, _fit(sub, label_w - 6, 0.85 * scale), (4, y0 + ch // 2 + int(20 * scale)), 0.85 * scale, (90,) * 3)
    return panel


def contact_sheet(panels: Sequence[np.ndarray], max_width: int = 3200) -> np.ndarray:
    """Every panel in one image: a grid of ⌈√n⌉ panels a row, each scaled to one height, at most
    `max_width` pixels wide.

    Returns:
        [H, W, 3] uint8 RGB.
    """
    if not panels:
        raise ValueError("contact_sheet needs at least one panel")
    per_row = math.ceil(math.sqrt(len(panels)))
    height = min(p.shape[0] for p in panels)
    scaled = [
        cv2.resize(p, (max(1, round(p.shape[1] * height / p.shape[0])), height), interpolation=cv2.INTER_AREA)
        if p.shape[0] != height
        else p
        for p in panels
    ]
    rows = []
    for k in range(0, len(scaled), per_row):
        row = scaled[k : k + per_row]
        gap = np.full((height, 8, 3), 255, np.uint8)
        parts = [row[0]] + [x for p in row[1:] for x in (gap, p)]
        rows.append(np.concatenate(parts, axis=1))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 8), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    sheet = np.concatenate(rows, axis=0)
    if sheet.shape[1] > max_width:
        s = max_width / sheet.shape[1]
        sheet = cv2.resize(sheet, (max_width, max(1, round(sheet.shape[0] * s))), interpolation=cv2.INTER_AREA)
    return sheet


def write_png(path, image: np.ndarray) -> None:
    """Write an RGB image as PNG (the parent folder is created)."""
    from pathlib import Path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 6]):
        raise OSError(f"{path}: OpenCV could not write the PNG")
