import numpy as np
import pytest

from vidihand.hands.render import (
    FINGER_COLORS,
    LEFT_COLOR,
    RIGHT_COLOR,
    draw_mesh_overlay,
    draw_skeleton_overlay,
    rasterize,
)

K = (100.0, 100.0, 20.0, 15.0)  # fx, fy, cx, cy for a 30 x 40 image
H, W = 30, 40


def lift(uv, z):
    """Camera-frame points that project to pixel coordinates uv at depth z."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.broadcast_to(np.asarray(z, dtype=np.float64), uv.shape[:1])
    return np.stack([(uv[:, 0] - K[2]) * z / K[0], (uv[:, 1] - K[3]) * z / K[1], z], 1)


def brute_force_inside(tri_uv):
    """Pixel centres strictly inside a 2D triangle, and those too close to an edge to call."""
    ys, xs = np.mgrid[0:H, 0:W] + 0.5
    p = np.stack([xs, ys], -1)
    a, b, c = tri_uv

    def edge(p0, p1):
        return (p1[0] - p0[0]) * (p[..., 1] - p0[1]) - (p1[1] - p0[1]) * (p[..., 0] - p0[0])

    e = np.stack([edge(a, b), edge(b, c), edge(c, a)], -1)
    sign = np.sign(edge(a, b)[0, 0] * 0 + ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])))
    inside = (e * sign > 1e-6).all(-1)
    ambiguous = (np.abs(e) <= 1e-6).any(-1)
    return inside, ambiguous


@pytest.mark.parametrize("winding", [(0, 1, 2), (0, 2, 1)])
def test_single_triangle_covers_exactly_the_pixel_centres_inside(winding):
    tri_uv = np.array([[3.2, 2.7], [35.9, 8.1], [12.4, 27.3]])
    verts = lift(tri_uv, [1.0, 1.5, 2.0])
    r = rasterize(verts, np.array([winding]), K, H, W)
    inside, ambiguous = brute_force_inside(tri_uv)
    mask = r.mask()
    assert inside.sum() > 200
    assert np.array_equal(mask[~ambiguous], inside[~ambiguous])
    assert np.all(r.face == 0) and np.all(np.diff(r.pixels) > 0)


def test_perspective_correct_depth_and_barycentrics():
    tri_uv = np.array([[1.0, 1.0], [39.0, 2.0], [5.0, 29.0]])
    verts = lift(tri_uv, [0.5, 3.0, 1.2])  # strongly slanted plane
    r = rasterize(verts, np.array([[0, 1, 2]]), K, H, W)
    point = r.bary @ verts  # 3D point the barycentrics name
    cols, rows = r.pixels % W, r.pixels // W
    assert np.allclose(point[:, 0] / point[:, 2] * K[0] + K[2], cols + 0.5, atol=1e-9)
    assert np.allclose(point[:, 1] / point[:, 2] * K[1] + K[3], rows + 0.5, atol=1e-9)
    assert np.allclose(point[:, 2], r.depth, atol=1e-12)
    n = np.cross(verts[1] - verts[0], verts[2] - verts[0])
    assert np.allclose((point - verts[0]) @ n, 0, atol=1e-12)
    assert np.allclose(r.bary.sum(1), 1) and (r.bary > -1e-9).all()


def test_nearer_triangle_wins_regardless_of_order():
    near_tri = lift(np.array([[0.0, 0.0], [30.0, 0.0], [0.0, 30.0]]), 1.0)
    far_tri = lift(np.array([[10.0, 5.0], [40.0, 5.0], [40.0, 30.0]]), 2.0)
    for order in ([near_tri, far_tri], [far_tri, near_tri]):
        verts = np.concatenate(order)
        r = rasterize(verts, np.array([[0, 1, 2], [3, 4, 5]]), K, H, W)
        near_id = 0 if order[0] is near_tri else 1
        face, depth = r.face_image(), r.depth_image()
        # (row 7, col 12): inside both; (row 20, col 38): only the far one; (row 25, col 2): only near.
        assert face[7, 12] == near_id and np.isclose(depth[7, 12], 1.0)
        assert face[20, 38] == 1 - near_id and np.isclose(depth[20, 38], 2.0)
        assert face[25, 2] == near_id
        assert face[29, 5] == -1 and np.isinf(depth[29, 5])


def test_interpenetrating_triangles_split_along_intersection():
    # Two triangles crossing each other in depth: left part of one is nearer, right part the other.
    a = lift(np.array([[0.0, 0.0], [40.0, 0.0], [20.0, 30.0]]), [1.0, 3.0, 2.0])
    b = lift(np.array([[0.0, 0.0], [40.0, 0.0], [20.0, 30.0]]), [3.0, 1.0, 2.0])
    r = rasterize(np.concatenate([a, b]), np.array([[0, 1, 2], [3, 4, 5]]), K, H, W)
    face = r.face_image()
    assert face[3, 5] == 0 and face[3, 34] == 1


def test_shared_edge_leaves_no_cracks_and_offscreen_is_clipped():
    quad_uv = np.array([[-10.0, -7.0], [52.0, -5.0], [50.0, 40.0], [-8.0, 38.0]])  # larger than the image
    verts = lift(quad_uv, [1.0, 1.3, 1.7, 1.2])
    r = rasterize(verts, np.array([[0, 1, 2], [0, 2, 3]]), K, H, W)
    assert r.mask().all()
    assert len(r.pixels) == H * W


def test_faces_behind_near_plane_are_dropped():
    verts = np.array([[0.0, 0.0, -1.0], [0.1, 0.0, 1.0], [0.0, 0.1, 1.0]])
    r = rasterize(verts, np.array([[0, 1, 2]]), K, H, W)
    assert len(r.pixels) == 0
    assert rasterize(verts, np.zeros((0, 3), int), K, H, W).mask().sum() == 0


def square_mesh(center_uv, half, z):
    """A closed box whose camera-facing side is the square of pixels centre ± half at depth z
    (hands are closed meshes; the overlay culls back faces), one vertex per face corner so it
    shades flat. Some faces wound inwards on purpose: the overlay orients them."""
    uv = np.array(center_uv) + np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    front = lift(uv, z)
    corners = np.concatenate([front, front * (z + 0.05) / z])
    quads = [(0, 1, 2, 3), (4, 7, 6, 5), (0, 4, 5, 1), (1, 5, 6, 2), (2, 6, 7, 3), (3, 7, 4, 0)]
    verts = np.concatenate([corners[list(q)] for q in quads])
    faces = np.concatenate([[[4 * i, 4 * i + 1, 4 * i + 2], [4 * i, 4 * i + 2, 4 * i + 3]] for i in range(6)])
    return verts, faces


def test_mesh_overlay_blends_side_colours_only_on_the_hands():
    frame = np.zeros((H, W, 3), np.uint8)
    frame[:, :, 1] = 200  # a green "scene" that would occlude nothing: overlays go on top anyway
    left_v, faces = square_mesh((10, 15), 6, 0.5)
    right_v, _ = square_mesh((30, 15), 6, 0.5)
    out = draw_mesh_overlay(frame, [("left", left_v), ("right", right_v)], faces, K, alpha=1.0)
    assert out.dtype == np.uint8 and out.shape == frame.shape and out is not frame
    assert np.array_equal(frame[:, :, 1], np.full((H, W), 200))  # input untouched
    # A face towards the camera under a headlight is lit fully: ambient + diffuse = 1.
    assert np.array_equal(out[15, 10], LEFT_COLOR) and np.array_equal(out[15, 30], RIGHT_COLOR)
    assert np.array_equal(out[2, 20], frame[2, 20])  # outside both hands
    half = draw_mesh_overlay(frame, [("left", left_v)], faces, K, alpha=0.5)
    assert np.allclose(half[15, 10], 0.5 * np.array(LEFT_COLOR) + 0.5 * frame[15, 10], atol=1)
    # Per-side faces, and the nearer hand covers the farther one.
    far_v, _ = square_mesh((14, 15), 6, 1.0)
    out = draw_mesh_overlay(frame, [("right", far_v), ("left", left_v)], {"left": faces, "right": faces}, K, alpha=1.0)
    assert np.array_equal(out[15, 12], LEFT_COLOR)
    assert np.array_equal(draw_mesh_overlay(frame, [], faces, K), frame)


def test_skeleton_overlay_draws_finger_colours_at_the_joints():
    frame = np.full((120, 160, 3), 30, np.uint8)
    Kb = (200.0, 200.0, 80.0, 60.0)
    joints = np.zeros((21, 3))
    joints[:, 2] = 0.5
    for f in range(5):  # five straight fingers fanning upwards from the wrist
        for k in range(1, 5):
            joints[4 * f + k, 0] = (f - 2) * 0.02 * k / 4
            joints[4 * f + k, 1] = -0.03 * k
    out = draw_skeleton_overlay(frame, [("right", joints)], Kb, alpha=1.0)
    tip_u = int(200 * joints[8, 0] / 0.5 + 80)  # index tip
    tip_v = int(200 * joints[8, 1] / 0.5 + 60)
    assert np.array_equal(out[tip_v, tip_u], FINGER_COLORS["right"][1])
    thumb_mid = 0.5 * (joints[2] + joints[3])
    u, v = int(200 * thumb_mid[0] / 0.5 + 80), int(200 * thumb_mid[1] / 0.5 + 60)
    assert np.array_equal(out[v, u], FINGER_COLORS["right"][0])
    assert np.array_equal(out[110, 150], frame[110, 150])
    left = draw_skeleton_overlay(frame, [("left", joints)], Kb, alpha=1.0)
    assert np.array_equal(left[tip_v, tip_u], FINGER_COLORS["left"][1])
    assert not set(map(tuple, FINGER_COLORS["left"])) & set(map(tuple, FINGER_COLORS["right"]))
    # A hand entirely behind the camera draws nothing; no crash.
    behind = joints.copy()
    behind[:, 2] = -0.5
    assert np.array_equal(draw_skeleton_overlay(frame, [("left", behind)], Kb), frame)
