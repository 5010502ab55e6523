import math

import cv2
import numpy as np
import pytest

from sitl_mock.sim.camera import CameraConfig, DownwardCamera, GroundDistractor
from sitl_mock.sim.platform import PlatformConfig, PlatformPose

W, H = 640, 480
F_PX = 320.0 / math.tan(math.radians(50.0))  # (width / 2) / tan(hfov / 2)
CX, CY = 320.0, 240.0
MOUNT_BODY = np.array([0.15, 0.0, 0.0])
DECK_BGR = PlatformConfig().color_bgr

# Far from every test's platform, so it does not show up in "ground only" views.
NO_PLATFORM = PlatformPose(north=500.0, east=500.0, yaw=0.0)


# ---- an independent camera model, written out from the definitions -------


def _rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# Columns: where the camera's x (image right), y (image down) and z (optical axis) point in body FRD.
CAM_AXES_IN_BODY = np.column_stack(([0, 1, 0], [-1, 0, 0], [0, 0, 1])).astype(float)


def expected_pixel(p_world, p_body, roll, pitch, yaw):
    R_wb = _rot_z(yaw) @ _rot_y(pitch) @ _rot_x(roll)
    c_world = np.asarray(p_body, float) + R_wb @ MOUNT_BODY
    x, y, z = (R_wb @ CAM_AXES_IN_BODY).T @ (np.asarray(p_world, float) - c_world)
    return F_PX * x / z + CX, F_PX * y / z + CY


def pixel_ray_world(u, v, p_body, roll, pitch, yaw):
    """Camera centre and world direction of the ray through pixel (u, v)."""
    R_wb = _rot_z(yaw) @ _rot_y(pitch) @ _rot_x(roll)
    c_world = np.asarray(p_body, float) + R_wb @ MOUNT_BODY
    d_cam = np.stack([(u - CX) / F_PX, (v - CY) / F_PX, np.ones_like(u)], axis=-1)
    return c_world, d_cam @ (R_wb @ CAM_AXES_IN_BODY).T


def red_mask(img, min_value=60):
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    return ((h <= 10) | (h >= 170)) & (s > 120) & (v > min_value)


def top_mask(img):
    """Red pixels bright enough to be the deck top (the box sides are drawn darker)."""
    return red_mask(img, min_value=170)


def pixel_centres_inside(poly_px):
    """H x W mask of the pixels whose centre lies inside a convex image polygon."""
    x, y = poly_px[:, 0], poly_px[:, 1]
    orientation = np.sign(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    vs, us = np.mgrid[0:H, 0:W]
    inside = np.ones((H, W), bool)
    for a, b in zip(poly_px, np.roll(poly_px, -1, axis=0)):
        inside &= orientation * ((b[0] - a[0]) * (vs - a[1]) - (b[1] - a[1]) * (us - a[0])) >= 0
    return inside


# ---- fixtures ---------------------------------------------------------------


@pytest.fixture(scope="module")
def clean_cam():
    return DownwardCamera(CameraConfig(noise_std=0.0), seed=3)


@pytest.fixture(scope="module")
def noisy_cam():
    return DownwardCamera(CameraConfig(), seed=3)


# ---- projection -------------------------------------------------------------


def test_intrinsics():
    K = CameraConfig().intrinsics()
    np.testing.assert_allclose(K, [[F_PX, 0, CX], [0, F_PX, CY], [0, 0, 1]])
    assert F_PX == pytest.approx(268.51, abs=0.01)


def test_level_projection_by_hand(clean_cam):
    # Body 4 m above the deck top (z = -4.5); the camera is 0.15 m forward of it.
    p_body = [1.0, 2.0, -4.5]
    deck_centre = [2.0, 2.5, -0.5]  # 0.85 m ahead of the camera, 0.5 m right, 4 m below
    u, v = clean_cam.project(deck_centre, p_body, 0.0, 0.0, 0.0)
    assert u == pytest.approx(CX + F_PX * 0.5 / 4.0)  # right of the body -> image right
    assert v == pytest.approx(CY - F_PX * 0.85 / 4.0)  # ahead of the body -> image up
    # Straight below the camera is the principal point.
    assert clean_cam.project([1.15, 2.0, 0.0], p_body, 0.0, 0.0, 0.0) == pytest.approx((CX, CY))
    # Yawed 90 deg (nose east), a point east of the camera is ahead: image up.
    u, v = clean_cam.project([1.0, 3.15, 0.0], p_body, 0.0, 0.0, math.pi / 2)
    assert (u, v) == pytest.approx((CX, CY - F_PX * 1.0 / 4.5))


def test_points_behind_camera_do_not_project(clean_cam):
    assert clean_cam.project([0.0, 0.0, -10.0], [0.0, 0.0, -4.0], 0.0, 0.0, 0.0) is None


@pytest.mark.parametrize("roll_deg, pitch_deg, yaw_deg", [(10, 10, 30), (-12, 8, -30), (5, -10, 150)])
def test_tilted_projection_matches_independent_model(clean_cam, roll_deg, pitch_deg, yaw_deg):
    roll, pitch, yaw = map(math.radians, (roll_deg, pitch_deg, yaw_deg))
    p_body = [3.0, -2.0, -3.5]
    pose = PlatformPose(3.4, -1.7, 0.4)
    points = list(pose.corners_world(1.0)) + [pose.p_world_top, [1.0, -3.0, 0.0], [4.0, 0.0, 0.0]]
    for p in points:
        assert clean_cam.project(p, p_body, roll, pitch, yaw) == pytest.approx(
            expected_pixel(p, p_body, roll, pitch, yaw), abs=1e-9
        )


def test_ground_homography_matches_project(clean_cam):
    rng = np.random.default_rng(0)
    p_body, att = [10.0, -4.0, -3.0], (0.15, -0.1, 2.0)
    Hg = clean_cam.ground_homography(p_body, *att)
    for north, east in rng.uniform(-3, 3, (20, 2)) + [10.0, -4.0]:
        uvw = Hg @ [north, east, 1.0]
        assert uvw[:2] / uvw[2] == pytest.approx(clean_cam.project([north, east, 0.0], p_body, *att), abs=1e-9)


# ---- rendering geometry -----------------------------------------------------


def test_tilted_render_shows_platform_where_projected(clean_cam):
    roll, pitch, yaw = map(math.radians, (10, 10, 30))
    p_body = [3.0, -2.0, -3.5]
    pose = PlatformPose(3.4, -1.7, 0.4)
    img = clean_cam.render(p_body, roll, pitch, yaw, pose)
    mask = red_mask(img)
    u, v = expected_pixel(pose.p_world_top, p_body, roll, pitch, yaw)
    assert 0 <= u < W and 0 <= v < H
    assert mask[round(v), round(u)]
    # 1.5 m beside the deck on the ground: grass, not platform.
    u, v = expected_pixel([3.4, -3.6, 0.0], p_body, roll, pitch, yaw)
    assert 0 <= u < W and 0 <= v < H
    assert not mask[round(v), round(u)]
    # The deck covers the pixels whose centres lie inside its independently projected corners.
    # (The camera is over the deck footprint, so no side face shows.)
    corners_px = np.array([expected_pixel(p, p_body, roll, pitch, yaw) for p in pose.corners_world(1.0)])
    expected = pixel_centres_inside(corners_px)
    iou = (mask & expected).sum() / (mask | expected).sum()
    assert iou > 0.98


@pytest.mark.parametrize(
    "height_above_deck_m, offset_ne_m, deck_yaw",
    [(1.5, (0.2, -0.3), 0.0), (3.0, (-0.4, 0.1), 0.7), (5.0, (0.0, 0.45), -1.2)],
)
def test_level_platform_centroid_matches_projection(noisy_cam, height_above_deck_m, offset_ne_m, deck_yaw):
    pose = PlatformPose(20.0, -7.0, deck_yaw)
    # Camera over the deck footprint, so no side face is visible and the red blob is the top alone.
    p_body = [20.0 + offset_ne_m[0] - 0.15, -7.0 + offset_ne_m[1], -0.5 - height_above_deck_m]
    img = noisy_cam.render(p_body, 0.0, 0.0, 0.0, pose)
    ys, xs = np.nonzero(red_mask(img))
    u, v = noisy_cam.project(pose.p_world_top, p_body, 0.0, 0.0, 0.0)
    assert xs.mean() == pytest.approx(u, abs=1.0)
    assert ys.mean() == pytest.approx(v, abs=1.0)
    side_px = F_PX * 1.0 / height_above_deck_m
    assert len(xs) == pytest.approx(side_px**2, rel=0.05)


def test_ground_texture_lands_where_the_ray_hits(clean_cam):
    """Sample the rendered ground against the texture looked up at the ray's ground hit."""
    texture = clean_cam.ground_texture_bgr.astype(float)
    n_tex = texture.shape[0]
    s = clean_cam.config.texture_m_per_px
    p_body, att = [1234.5, -987.6, -1.2], (0.12, -0.08, 0.9)  # low: finest mip level; far from the origin
    img = clean_cam.render(p_body, *att, NO_PLATFORM).astype(float)
    rng = np.random.default_rng(1)
    u = rng.uniform(5, W - 5, 400)
    v = rng.uniform(5, H - 5, 400)
    ui, vi = np.round(u), np.round(v)
    c_world, d_world = pixel_ray_world(ui, vi, p_body, *att)
    t = -c_world[2] / d_world[:, 2]
    north, east = c_world[0] + t * d_world[:, 0], c_world[1] + t * d_world[:, 1]

    def sample(north, east):
        tx, ty = east / s, -north / s  # module docstring: north-up map, 1 texel = s metres
        x0, y0 = np.floor(tx), np.floor(ty)
        fx, fy = (tx - x0)[:, None], (ty - y0)[:, None]
        x0, y0 = x0.astype(int) % n_tex, y0.astype(int) % n_tex
        x1, y1 = (x0 + 1) % n_tex, (y0 + 1) % n_tex
        top = texture[y0, x0] * (1 - fx) + texture[y0, x1] * fx
        bottom = texture[y1, x0] * (1 - fx) + texture[y1, x1] * fx
        return top * (1 - fy) + bottom * fy

    rendered = img[vi.astype(int), ui.astype(int)]
    err = np.abs(rendered - sample(north, east)).mean()
    shifted = np.abs(rendered - sample(north + 0.03, east)).mean()  # 3 cm off
    assert err < 1.5
    assert shifted > 3.0 * err + 2.0


def test_partial_view_renders_only_the_visible_half(clean_cam):
    # Deck centre straight to the camera's left at the left image border: u = 0.
    h = 3.0  # camera above the deck top
    p_body = [0.0, 0.0, -0.5 - h]
    pose = PlatformPose(0.15, -h * CX / F_PX, 0.0)
    img = clean_cam.render(p_body, 0.0, 0.0, 0.0, pose)
    top = top_mask(img)
    side_px = F_PX / h
    assert top.sum() == pytest.approx(side_px**2 / 2, rel=0.06)
    assert np.nonzero(top)[1].max() < side_px / 2 + 2


def test_corners_behind_camera_do_not_break_rendering(clean_cam):
    # Camera just beside the deck edge and below... pitched up hard: most deck corners are behind it.
    pose = PlatformPose(0.0, 0.0, 0.0)
    img = clean_cam.render([0.9, 0.0, -0.7], 0.0, math.radians(-70), 0.0, pose)
    assert img.shape == (H, W, 3)
    assert red_mask(img).any()


def test_camera_close_to_deck_sees_mostly_platform(noisy_cam):
    pose = PlatformPose(5.0, 5.0, 0.3)
    img = noisy_cam.render([4.85, 5.0, -0.8], 0.0, 0.0, 0.0, pose)  # camera 0.3 m above the top, over its centre
    assert red_mask(img).mean() > 0.95


@pytest.mark.parametrize("p_body", [[0.0, 0.0, -0.3], [0.0, 0.0, -0.5], [3.0, 0.0, 0.2]])
def test_camera_in_box_or_ground_gives_dark_frame(noisy_cam, p_body):
    img = noisy_cam.render(p_body, 0.0, 0.0, 0.0, PlatformPose(0.15, 0.0, 0.0))
    assert img.shape == (H, W, 3)
    assert img.mean() < 80


def test_horizon_in_view_shows_sky(clean_cam):
    img = clean_cam.render([0.0, 0.0, -5.0], math.radians(75), 0.0, 0.0, NO_PLATFORM)
    b, g, r = (img[..., i].astype(int) for i in range(3))
    sky = (b > r + 20) & (b > 180)
    # Rolled right 75 deg: the camera looks left of the vehicle, up is at the image's left.
    assert sky[:, : W // 4].mean() > 0.8
    assert not sky[:, -W // 4 :].any()


def test_side_faces_are_darker_and_visible_from_outside(clean_cam):
    pose = PlatformPose(2.0, 1.0, 0.0)
    img = clean_cam.render([3.2, 1.0, -1.2], 0.0, math.radians(-17), 0.0, pose)
    red = red_mask(img)
    top = top_mask(img)
    assert top.sum() > 1000
    assert (red & ~top).sum() > 1000  # the north face, in the darker shade


# ---- ground look, noise and hooks -------------------------------------------


def _ground_grey(cam, p_body=(7.0, 3.0, -3.0)):
    return cv2.cvtColor(cam.render(list(p_body), 0.0, 0.0, 0.0, NO_PLATFORM), cv2.COLOR_BGR2GRAY).astype(float)


def test_ground_is_textured_at_several_scales(clean_cam):
    g = _ground_grey(clean_cam)
    noise_std = CameraConfig().noise_std
    assert g.std() > 4 * noise_std
    coarse = cv2.resize(g, (W // 32, H // 32), interpolation=cv2.INTER_AREA)  # ~25 cm cells at 3 m
    assert coarse.std() > 2 * noise_std
    fine = g - cv2.GaussianBlur(g, (0, 0), 2.0)  # a few pixels
    assert fine.std() > noise_std


def test_grass_is_green_and_not_red(clean_cam):
    img = clean_cam.render([7.0, 3.0, -3.0], 0.0, 0.0, 0.0, NO_PLATFORM)
    b, g, r = (img[..., i].mean() for i in range(3))
    assert g > r and g > b
    assert red_mask(img).mean() < 0.001


def test_asphalt_is_grey_and_textured():
    cam = DownwardCamera(CameraConfig(ground_texture="asphalt", noise_std=0.0), seed=3)
    img = cam.render([7.0, 3.0, -3.0], 0.0, 0.0, 0.0, NO_PLATFORM)
    assert cv2.cvtColor(img, cv2.COLOR_BGR2HSV)[..., 1].mean() < 30
    assert cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).std() > 8


def test_texture_tiles_seamlessly(clean_cam):
    """Across the wrap-around seam the texture changes no more than between neighbours inside it.

    Compared at the same noise-lattice phase (column 1024 sits on a lattice point like column 0).
    """
    t = clean_cam.ground_texture_bgr.astype(float)
    n = t.shape[0]
    for seam, inner in ((t[:, -1] - t[:, 0], t[:, n // 2 - 1] - t[:, n // 2]), (t[-1] - t[0], t[n // 2 - 1] - t[n // 2])):
        assert np.abs(seam).mean() == pytest.approx(np.abs(inner).mean(), rel=0.1)


def test_rendering_is_deterministic_under_a_seed():
    def frames(seed):
        cam = DownwardCamera(CameraConfig(), seed=seed)
        pose = PlatformPose(1.0, 0.0, 0.2)
        return [cam.render([0.5, 0.2 * i, -3.0], 0.05, -0.03, 0.1 * i, pose) for i in range(3)]

    a, b, c = frames(3), frames(3), frames(4)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])
    assert not np.array_equal(a[0], a[1])


def test_pixel_noise_has_the_configured_std(clean_cam, noisy_cam):
    p_body = [7.0, 3.0, -3.0]
    diffs = [
        noisy_cam.render(p_body, 0.0, 0.0, 0.0, NO_PLATFORM).astype(float)
        - clean_cam.render(p_body, 0.0, 0.0, 0.0, NO_PLATFORM).astype(float)
        for _ in range(2)
    ]
    for d in diffs:
        assert d.std() == pytest.approx(CameraConfig().noise_std, rel=0.1)
    assert not np.array_equal(diffs[0], diffs[1])  # fresh noise each frame


def test_light_gain_scales_brightness(clean_cam):
    dim = DownwardCamera(CameraConfig(noise_std=0.0, light_gain=0.5), seed=3)
    assert _ground_grey(dim).mean() == pytest.approx(0.5 * _ground_grey(clean_cam).mean(), rel=0.03)


@pytest.mark.parametrize("angle_deg, along_axis", [(0.0, 1), (90.0, 0)])
def test_motion_blur_smears_along_its_direction(clean_cam, angle_deg, along_axis):
    config = CameraConfig(noise_std=0.0, motion_blur_px=12.0, motion_blur_angle_deg=angle_deg)
    sharp, blurred = _ground_grey(clean_cam), _ground_grey(DownwardCamera(config, seed=3))

    def kept(axis):
        return np.abs(np.diff(blurred, axis=axis)).mean() / np.abs(np.diff(sharp, axis=axis)).mean()

    across_axis = 1 - along_axis
    assert kept(along_axis) < 0.6 * kept(across_axis)


def test_distractor_is_drawn_on_the_ground():
    distractor = GroundDistractor(north_m=1.0, east_m=-1.5, size_m=0.8, yaw_rad=0.3)
    cam = DownwardCamera(CameraConfig(noise_std=0.0, distractor=distractor), seed=3)
    p_body = [0.0, 0.0, -4.0]
    img = cam.render(p_body, 0.0, 0.0, 0.0, NO_PLATFORM)
    ys, xs = np.nonzero(red_mask(img))
    u, v = expected_pixel([1.0, -1.5, 0.0], p_body, 0.0, 0.0, 0.0)
    assert (xs.mean(), ys.mean()) == pytest.approx((u, v), abs=1.0)
    assert len(xs) == pytest.approx((0.8 * F_PX / 4.0) ** 2, rel=0.06)


def test_a_strip_distractor_is_aspect_times_as_wide_across_its_heading():
    strip = GroundDistractor(north_m=0.0, east_m=0.0, size_m=0.8, yaw_rad=0.0, aspect=2.0)
    cam = DownwardCamera(CameraConfig(noise_std=0.0, distractor=strip), seed=3)
    img = cam.render([0.0, 0.0, -4.0], 0.0, 0.0, 0.0, NO_PLATFORM)
    ys, xs = np.nonzero(red_mask(img))
    # Heading north: 0.8 m along the image's v axis, 1.6 m along u.
    assert (xs.max() - xs.min()) / (ys.max() - ys.min()) == pytest.approx(2.0, rel=0.05)
    assert len(xs) == pytest.approx(2.0 * (0.8 * F_PX / 4.0) ** 2, rel=0.06)


def test_unknown_texture_is_rejected():
    with pytest.raises(ValueError):
        CameraConfig(ground_texture="lava")


@pytest.mark.parametrize("height_m", [3.0, 6.0])
def test_the_ground_near_the_deck_is_bilinear_and_only_the_background_nearest(height_m):
    """nearest_background changes the ground's pixels only away from the deck: every pixel within
    detail_margin_px of the deck's box (and the box itself) is the same as in an all-bilinear frame."""
    pose = PlatformPose(north=0.3, east=0.2, yaw=0.3)
    fast = DownwardCamera(CameraConfig(noise_std=0.0), seed=3)
    full = DownwardCamera(CameraConfig(noise_std=0.0, nearest_background=False), seed=3)
    view = ([0.0, 0.1, -height_m], 0.05, -0.04, 0.4)
    diff = np.abs(fast.render(*view, pose).astype(int) - full.render(*view, pose).astype(int)).max(axis=2)
    # The box's image: its top and feet projected independently of the renderer.
    box = np.vstack((pose.corners_world(1.0), pose.corners_world(1.0) * [1.0, 1.0, 0.0]))
    uv = np.array([expected_pixel(p, *view) for p in box])
    m = CameraConfig().detail_margin_px
    near = np.zeros(diff.shape, bool)
    near[max(int(uv[:, 1].min()) - m, 0):int(uv[:, 1].max()) + m, max(int(uv[:, 0].min()) - m, 0):int(uv[:, 0].max()) + m] = True
    assert diff[near].max() == 0
    assert (diff[~near] > 0).mean() > 0.5          # the background is sampled otherwise


def test_constant_frames_are_not_written_into_by_later_frames(noisy_cam):
    """The in-box frame is copied from a cached one; the sensor's noise must not accumulate in the cache."""
    inside = ([0.0, 0.0, -0.3], 0.0, 0.0, 0.0)
    first = noisy_cam.render(*inside, PlatformPose(0.0, 0.0, 0.0)).astype(float)
    for _ in range(20):
        last = noisy_cam.render(*inside, PlatformPose(0.0, 0.0, 0.0)).astype(float)
    assert abs(last.mean() - first.mean()) < 0.5


def test_a_barrel_lens_shows_what_lies_beyond_the_pinhole_image_where_the_lens_puts_it():
    """A deck whose centre projects 18 px left of a pinhole image is inside the barrel lens's view; it must be
    drawn at its distorted projection (OpenCV's model), not smeared from the pinhole image's border."""
    config = CameraConfig(noise_std=0.0, distortion=(-0.2, 0.05, 0.001, 0.0))
    cam = DownwardCamera(config, seed=3)
    p_body, pose = [0.0, 0.0, -4.0], PlatformPose(north=3.2, east=-4.4, yaw=0.0)
    p_cam, R_world_cam = cam.camera_pose(p_body, 0.0, 0.0, 0.0)
    centre_cam = R_world_cam.T @ (pose.p_world_top - p_cam)
    assert expected_pixel(pose.p_world_top, p_body, 0.0, 0.0, 0.0)[0] < 0.0       # beyond the pinhole image
    lens_uv, _ = cv2.projectPoints(centre_cam.reshape(1, 1, 3), np.zeros(3), np.zeros(3), config.intrinsics(),
                                   np.array(config.distortion))
    u, v = lens_uv.ravel()
    assert 0.0 < u < W and 0.0 < v < H
    ys, xs = np.nonzero(top_mask(cam.render(p_body, 0.0, 0.0, 0.0, pose)))
    assert len(xs) > 100
    assert np.hypot(xs.mean() - u, ys.mean() - v) < 6.0    # the top's centroid near its centre's image
