"""Finds the red square deck in a downward camera frame and returns its image centroid.

Palafox et al. 2019, section 3.2, Algorithm 1: BGR -> HSV, red colour mask,
Gaussian blur, Canny edges, Hough line transform, polygon fitting, centroid
from the first-order moment of area. Two routes share everything but the
polygon fitting:

* ``method="hough"`` is the paper's: the sides of the quadrilateral come from
  ``cv2.HoughLinesP`` segments on the Canny edges of the blurred mask,
  grouped into four sides whose lines are intersected (see ``_fit_by_hough``).
  That is polygon fitting *from the lines*, as step 8 reads; the alternative
  of approxPolyDP on the segments' endpoints would put the corners where the
  segments stop short of the blur-rounded corners, pixels inside the true ones.
* ``method="contours"`` is what the authors' published code did instead: the
  outline of the blurred mask (``cv2.findContours``) reduced to four vertices
  by ``cv2.approxPolyDP``.

Both then refine each side with a total-least-squares line through the
boundary points between its two corners (contour points, or Canny edge pixels)
and intersect adjacent sides, which gives sub-pixel corners even though the
blur rounds the corners off.

A lens that is not a pinhole (a wide-angle camera's barrel distortion) bows
the deck's straight sides, most near the image's borders, where a deck close
below reaches. Given the camera's calibration (``lens``), the contour route
undistorts the outline's points first, fits and checks the quadrilateral (and
its area, which the caller expects of a pinhole camera) in the undistorted
image, and gives the corners and the centre back in the camera's own pixels.
Measured (sitl_mock's renderer, k1 -0.2, `python -m
sitl_mock.lab.detection_matrix --grid`): fitted in the image as it is, a 1 m
deck at 0.8 m was found in none of the frames, in every one of its 432 cells.

Centroid: the paper's first-order moment of area of the polygon
(``centroid="moments"``) is the centre of the *image* of the square, which
under perspective is not the image of the square's centre. Perspective maps
lines to lines, and the centre of a square is where its diagonals cross, so
the crossing of the image quadrilateral's diagonals (``centroid="diagonals"``)
is the projection of the deck's centre exactly, at any tilt.

Pixel convention (OpenCV's, as ``sitl_mock.sim.camera``): integer (u, v) is the
centre of pixel ``img[v, u]``, so pixel indices are coordinates as they are.
Two boundary-point sources need a correction to sit on the mask's edge
itself: contour points are the outermost mask pixels' centres (half a pixel
inside), and Canny's pixels are moved to the gradient peak (see
``_subpixel_edge_points``).

The box's side faces are the same red, only darker (lit from above), and at
an oblique view they join the top face into one blob. When a red blob's
brightness (HSV value) is clearly two-level, only the bright level is kept
(``split_shaded_sides``), so the quadrilateral is the deck top, whose centre is
the landing point. The split is Otsu's threshold on the blob's value
histogram, applied only if the two classes are well separated: a fixed ratio
to the brightest level fails once the top saturates in bright light.

Speed: red blobs are found on a sample of every 4th pixel of every 4th row
(the whole frame, or a search box around the last detection when that is
large), and only the box around each is converted and examined at full
resolution. A whole view whose every sample is the deck's red, of one
brightness, is a deck too close to detect and is answered from the sample. The
per-blob steps work on plain floats and single matrix products where numpy's
per-call cost would dominate (a deck's outline has a few hundred points, its
quadrilateral four).

A red thing touching the deck in the image (a tarp of the deck's red) joins
it into one blob that is no square. Such a blob is cut between its deepest
concave points, straight or along the deck's sides carried on to their hidden
corner, and a confident square piece taken as the deck (``separate_merged``);
a blob that cannot be cut so gives no deck rather than a wrong one.

Pure: no I/O, no clocks; a frame in, a ``Detection`` (or None) out.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, fields, replace

import cv2
import numpy as np

MODES = ("colour", "marker", "fused")      # see companion.core.markers for the tags
METHODS = ("contours", "hough")
CENTROIDS = ("diagonals", "moments")

_MAX_HUE = 180  # OpenCV's 8-bit hue runs 0..179 (degrees / 2)
_MASK_ON = 255
_ROI_WORTH_SHARE = 0.6  # a search box larger than this share of the frame is no faster than the whole frame
_LEVELS = np.arange(256.0)
_SAMPLE_STEP = 4  # blobs are found on every 4th pixel of every 4th row (a 160 x 120 sample of a 640 x 480 frame)
# A region of fewer pixels is searched at full resolution at once: finding its blobs on a sample first costs
# about as much as it saves (measured with sitl_mock.lab.bench_detection's tracking boxes).
_SAMPLE_MIN_PX = 20_000
_MAX_CUT_POINTS = 4  # a merged blob is cut between each pair of its deepest concave points, at most this many


@dataclass(frozen=True)
class DetectionConfig:
    """Every threshold of the deck detector (built from YAML by ``companion.config``)."""

    # What finds the deck: its red colour (the paper), its tags (companion.core.markers), or both (a blob
    # only where a tag confirms it).
    mode: str = "colour"
    method: str = "contours"
    centroid: str = "diagonals"
    # Red wraps around hue 0: keep hue <= hue_low_max or hue >= hue_high_min (OpenCV 0..179).
    hue_low_max: int = 10
    hue_high_min: int = 170
    sat_min: int = 120
    val_min: int = 50
    open_kernel_px: int = 3  # morphological opening of the red mask; 1 disables it
    # The deck top is the brightest red of its blob; the sides are shaded (the
    # simulator draws them at 0.7 of the top). A blob is split at Otsu's value
    # threshold when both classes' separation and contrast (see _otsu_u8) reach these.
    split_shaded_sides: bool = True
    split_min_separation: float = 5.0
    split_min_contrast: float = 0.08
    # Algorithm 1 step 5, on the mask of one blob. The contours route re-thresholds
    # the blur at half, which smooths pixel-noise jaggies without moving straight edges.
    blur_kernel_px: int = 5
    blur_sigma_px: float = 1.0
    canny_low: float = 50.0
    canny_high: float = 150.0
    hough_rho_px: float = 1.0
    hough_theta_rad: float = math.radians(1.0)
    hough_threshold: int = 15
    hough_min_line_length_px: float = 8.0
    hough_max_line_gap_px: float = 4.0
    # A segment whose normal is further than this from its side's is not part of the side (e.g. a rounded corner).
    hough_side_angle_tol_rad: float = math.radians(25.0)
    approx_epsilon_frac: float = 0.04  # of the outline's perimeter
    # Side refinement: boundary points within inlier_px of a side, leaving out trim_frac of it at each corner.
    side_fit_inlier_px: float = 2.5
    side_fit_trim_frac: float = 0.12
    # Shape rejection.
    min_area_px: int = 150
    max_blobs: int = 6  # only the largest red blobs are examined, which bounds the time on a very red frame
    max_side_ratio: float = 2.0  # longest / shortest side of the quadrilateral
    max_diagonal_ratio: float = 1.6  # longer / shorter diagonal (a rhombus is not a square)
    require_convex: bool = True
    min_fill_ratio: float = 0.9  # mask pixels vs. quadrilateral area, either way round
    area_tolerance: float = 2.0  # with an expected area: keep expected / tol <= area <= expected * tol
    border_margin_px: int = 2
    clipped_confidence_scale: float = 0.3
    # A red thing touching the deck in the image (a tarp of its red) joins it into one blob. A whole blob that
    # gives no deck, or one less confident than separate_below_confidence, is cut between its deepest concave
    # points (at least separate_min_depth of the blob's size deep) and each piece tried as the deck; the most
    # confident piece replaces the blob's own result if at least separate_min_confidence. A deck a cut
    # truncates is lopsided and of too little area, so less confident: on rendered merges (1 m deck, 2 m and
    # 1 x 2 m tarps of its red, 3-5 m), pieces of 0.6 or more were within 7 px of the deck's centre, one of
    # 0.53 was 11 px off; below the bar the blob gives what it gave, usually nothing.
    separate_merged: bool = True
    separate_below_confidence: float = 0.5
    separate_min_confidence: float = 0.6
    separate_min_depth: float = 0.03
    # Search near the last detection first: a box around it, grown by this share of its size (and twice that
    # after each frame without a detection) and at least roi_margin_px; off: every frame searched whole.
    track_roi: bool = True
    roi_grow: float = 0.5
    roi_margin_px: int = 24

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode: must be one of {MODES}, got {self.mode!r}")
        if self.method not in METHODS:
            raise ValueError(f"method: must be one of {METHODS}, got {self.method!r}")
        if self.centroid not in CENTROIDS:
            raise ValueError(f"centroid: must be one of {CENTROIDS}, got {self.centroid!r}")
        types = {f.name: f.type for f in fields(self)}
        for name, kind in types.items():
            value = getattr(self, name)
            expected = {"int": int, "float": (int, float), "bool": bool, "str": str}[kind]
            if not isinstance(value, expected) or (kind != "bool" and isinstance(value, bool)):
                raise ValueError(f"{name}: must be a {kind}, got {value!r}")
        _check_range("hue_low_max", self.hue_low_max, 0, _MAX_HUE - 1)
        _check_range("hue_high_min", self.hue_high_min, self.hue_low_max + 1, _MAX_HUE)
        _check_range("sat_min", self.sat_min, 0, 255)
        _check_range("val_min", self.val_min, 0, 255)
        _check_range("open_kernel_px", self.open_kernel_px, 1, 31)
        _check_range("split_min_separation", self.split_min_separation, 0.0, 1e3)
        _check_range("split_min_contrast", self.split_min_contrast, 0.0, 1.0)
        if self.blur_kernel_px < 1 or self.blur_kernel_px % 2 == 0:
            raise ValueError(f"blur_kernel_px: must be an odd integer >= 1 (1 = no blur), got {self.blur_kernel_px}")
        _check_range("blur_sigma_px", self.blur_sigma_px, 0.0, 50.0)
        _check_range("canny_low", self.canny_low, 0.0, 1e4)
        _check_range("canny_high", self.canny_high, self.canny_low, 1e4)
        _check_range("hough_rho_px", self.hough_rho_px, 0.1, 10.0)
        _check_range("hough_theta_rad", self.hough_theta_rad, 1e-3, math.radians(10.0))
        _check_range("hough_threshold", self.hough_threshold, 1, 10_000)
        _check_range("hough_min_line_length_px", self.hough_min_line_length_px, 1.0, 1e4)
        _check_range("hough_max_line_gap_px", self.hough_max_line_gap_px, 0.0, 1e4)
        _check_range("hough_side_angle_tol_rad", self.hough_side_angle_tol_rad, math.radians(1.0), math.radians(44.0))
        _check_range("approx_epsilon_frac", self.approx_epsilon_frac, 1e-3, 0.2)
        _check_range("side_fit_inlier_px", self.side_fit_inlier_px, 0.5, 20.0)
        _check_range("side_fit_trim_frac", self.side_fit_trim_frac, 0.0, 0.4)
        _check_range("min_area_px", self.min_area_px, 16, 10**8)
        _check_range("max_blobs", self.max_blobs, 1, 1000)
        _check_range("max_side_ratio", self.max_side_ratio, 1.0, 100.0)
        _check_range("max_diagonal_ratio", self.max_diagonal_ratio, 1.0, 100.0)
        _check_range("min_fill_ratio", self.min_fill_ratio, 0.0, 1.0)
        if not self.area_tolerance > 1.0:
            raise ValueError(f"area_tolerance: must be a ratio > 1, got {self.area_tolerance}")
        _check_range("border_margin_px", self.border_margin_px, 0, 100)
        _check_range("clipped_confidence_scale", self.clipped_confidence_scale, 0.0, 1.0)
        _check_range("separate_below_confidence", self.separate_below_confidence, 0.0, 1.0)
        _check_range("separate_min_confidence", self.separate_min_confidence, 0.0, 1.0)
        _check_range("separate_min_depth", self.separate_min_depth, 0.01, 0.5)


def _check_range(name: str, value: float, lo: float, hi: float) -> None:
    if not lo <= value <= hi:
        raise ValueError(f"{name}: must be in [{lo}, {hi}], got {value}")


@dataclass(frozen=True)
class Detection:
    """The deck as seen in one frame (pixels, OpenCV convention: (u, v) = (column, row)).

    corners_px: the deck top's corners, clockwise on screen starting from the one
        nearest the image's top-left (smallest u + v). For a clipped detection
        they are the minimum-area rectangle around the *visible* part instead.
    area_px: red deck-top pixels counted in the mask (the visible part if clipped).
    confidence: fill x squareness x area agreement, each in 0..1 (see
        ``PlatformDetector``), times ``clipped_confidence_scale`` if clipped.
    clipped: the deck top comes within ``border_margin_px`` of the image border,
        so part of it may be cut off: centroid_px is then the centre of the
        visible part (biased towards the image inside) whatever the centroid
        mode, and corners_px are not the deck's corners.
    visible_px: for a clipped detection, the outline of the visible part as a
        polygon (vertices on the border are cut points, the others are deck
        corners), from which the caller can rebuild the centre; empty otherwise.
    forward_px, deck_cam_m: from the deck's tags (``companion.core.markers``),
        else None: the pixel of the deck-top point a quarter of the deck's side
        ahead of its centre (so the deck's heading follows with the height),
        and the deck centre in the camera frame, metres (from solvePnP; its
        direction and range are sure where the tilt of one small tag is not).
    """

    centroid_px: tuple[float, float]
    corners_px: tuple[tuple[float, float], ...]
    area_px: float
    confidence: float
    clipped: bool
    method: str
    visible_px: tuple[tuple[float, float], ...] = ()
    forward_px: tuple[float, float] | None = None
    deck_cam_m: tuple[float, float, float] | None = None


class PlatformDetector:
    """Algorithm 1 of Palafox et al. 2019 on one BGR frame; see the module docstring.

    Candidates are the connected red blobs (deck top level only). An unclipped
    candidate must fit a convex quadrilateral with sides and diagonals close
    to equal, that its mask fills; its confidence is
    ``fill * (1 / side_ratio) * area_agreement``, where fill = min(mask / quad,
    quad / mask) area and area_agreement = 1 - |ln(area / expected)| / ln(area_tolerance)
    (1 without an expected area). A clipped candidate (touching the border)
    must be convex (mask / hull area >= min_fill_ratio) and, with an expected
    area, not larger than it allows; its shape cannot be checked, so it is
    kept only as a clipped, low-confidence detection.

    Choice among candidates: an unclipped one beats a clipped one; then the
    highest confidence if the expected area is given, else the largest (the
    deck is above the ground, so it looks larger than a same-sized red thing
    lying on it).

    A deck so close that it touches all four image borders is not detected
    (None): nothing in the frame then says where its centre is.
    """

    def __init__(self, config: DetectionConfig | None = None, lens: tuple[np.ndarray, np.ndarray] | None = None):
        """lens: the camera's calibration (K 3 x 3, OpenCV's distortion coefficients). With a distortion, the
        deck's sides are fitted as straight lines in the undistorted image (a wide-angle lens bows them: with
        k1 -0.2 the 1 m deck was found in none of the frames at 0.8 m), and its corners and centre are given
        back in the camera's own pixels; without one, or for the Hough route, the image as it is."""
        self.config = config if config is not None else DetectionConfig()
        c = self.config
        self._lens = None
        if lens is not None and np.any(np.asarray(lens[1], float) != 0.0):
            self._lens = (np.asarray(lens[0], float).reshape(3, 3), np.asarray(lens[1], float).ravel())
        self._hue_ranges = (
            (np.array([0, c.sat_min, c.val_min], np.uint8), np.array([c.hue_low_max, 255, 255], np.uint8)),
            (np.array([c.hue_high_min, c.sat_min, c.val_min], np.uint8), np.array([_MAX_HUE, 255, 255], np.uint8)),
        )
        # A hue window symmetric about a whole hue m (hue_low_max + hue_high_min even, as by default) is
        # |hue - m| >= m - hue_low_max: one absdiff and one inRange, 40 % faster than two inRanges and an or.
        centre, odd = divmod(c.hue_low_max + c.hue_high_min, 2)
        self._hue_fold = None if odd else (
            np.array([centre, 0, 0], np.uint8),
            np.array([centre - c.hue_low_max, c.sat_min, c.val_min], np.uint8), np.array([255, 255, 255], np.uint8),
        )
        self._open_kernel = np.ones((c.open_kernel_px, c.open_kernel_px), np.uint8) if c.open_kernel_px > 1 else None
        # Room around a blob's bounding box for the blur and Canny to see its outside.
        self._pad_px = c.blur_kernel_px // 2 + 2

    def red_fraction(self, bgr_frame: np.ndarray) -> float:
        """The share of the frame in the deck's colour (0..1), on the sample of every _SAMPLE_STEP-th pixel of
        every _SAMPLE_STEP-th row: a view that is mostly deck is a deck too close to be detected, not a lost
        one. (Sampled, not averaged: an average of red and ground is neither, and costs ten times more.)"""
        if not is_bgr8(bgr_frame):
            return 0.0
        height, width = bgr_frame.shape[:2]
        red = self.red_mask(_sample(bgr_frame, 0, 0, max(width // _SAMPLE_STEP, 1), max(height // _SAMPLE_STEP, 1)))
        return float(cv2.countNonZero(red)) / red.size

    def detect(self, bgr_frame: np.ndarray, expected_area_px: float | None = None,
               search_box: tuple[int, int, int, int] | None = None) -> Detection | None:
        """The deck in the frame, or None; never raises on a frame it cannot use (wrong shape, dtype, content).

        search_box (u0, v0, u1, v1): where the deck is expected (around the last detection); searched first,
        and the whole frame only if the deck is not found whole inside it. Either is searched in two steps:
        red blobs are found on a sample of every _SAMPLE_STEP-th pixel of every _SAMPLE_STEP-th row, and
        each is then examined at full resolution in a box around it."""
        if not is_bgr8(bgr_frame) or (expected_area_px is not None and not expected_area_px > 0.0):
            return None
        height, width = bgr_frame.shape[:2]
        box = worthwhile_box(search_box, width, height, min_side_px=8)
        if box is not None:
            found = self._best_in(bgr_frame, box, expected_area_px)
            if found is not None:
                return found
        return self._best_in(bgr_frame, (0, 0, width, height), expected_area_px)

    def red_mask(self, bgr: np.ndarray) -> np.ndarray:
        return self._red(cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV))

    def _red(self, hsv: np.ndarray) -> np.ndarray:
        """Algorithm 1's colour threshold: red wraps around hue 0."""
        if self._hue_fold is not None:
            centre, lo, hi = self._hue_fold
            return cv2.inRange(cv2.absdiff(hsv, centre), lo, hi)
        return cv2.bitwise_or(*(cv2.inRange(hsv, lo, hi) for lo, hi in self._hue_ranges))

    def _best_in(self, bgr: np.ndarray, region: tuple[int, int, int, int],
                 expected_area_px: float | None) -> Detection | None:
        best, best_key = None, None
        for box in self._blob_boxes(bgr, region):
            found = self._search(bgr, box, expected_area_px)
            key = None if found is None else _preference(found, expected_area_px)
            if key is not None and (best_key is None or key > best_key):
                best, best_key = found, key
        return best

    def _blob_boxes(self, bgr: np.ndarray, region: tuple[int, int, int, int]) -> list[tuple[int, int, int, int]]:
        """Full-resolution boxes (u0, v0, u1, v1) around the largest red blobs of the region (u0, v0, u1, v1),
        found on its sample of every s-th pixel of every s-th row (s = _SAMPLE_STEP): sample (x, y) is pixel
        (u0 + s x, v0 + s y), so a blob's pixels lie within s - 1 of its samples' bounding box. A blob on a
        side of the region that is not the image's border is left out: it goes on outside the region. A small
        region (under _SAMPLE_MIN_PX) is one box itself."""
        u0, v0, u1, v1 = region
        s, c = _SAMPLE_STEP, self.config
        cols, rows = (u1 - u0) // s, (v1 - v0) // s
        if (u1 - u0) * (v1 - v0) < _SAMPLE_MIN_PX or cols < 2 or rows < 2:
            return [region]
        height, width = bgr.shape[:2]
        hsv = cv2.cvtColor(_sample(bgr, u0, v0, cols, rows), cv2.COLOR_BGR2HSV)
        red = self._red(hsv)
        if (u1 - u0, v1 - v0) == (width, height) and cv2.countNonZero(red) == red.size and self._two_level(hsv) is None:
            # The whole view is the deck's red, of one brightness (no top to split from shaded sides): a deck too
            # close to detect, touching every border. At full resolution that costs a millisecond to find nothing
            # (on the deck, and taking off from it or touching down on it, a quarter of a campaign's frames).
            return []
        blobs, _ = cv2.findContours(red, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        areas = [cv2.contourArea(b) for b in blobs]
        cut_sides = (u0 > 0, v0 > 0, u1 < width, v1 < height)
        pad = s + self._pad_px
        boxes = []
        for i in sorted(range(len(blobs)), key=areas.__getitem__, reverse=True)[: c.max_blobs]:
            x, y, w, h = cv2.boundingRect(blobs[i])
            at_side = (x <= 0, y <= 0, x + w >= cols, y + h >= rows)
            # The samples' box times s * s bounds the blob's pixel count from above (its area is not monotone
            # in the contour's, so every one of the largest is looked at).
            if s * s * w * h < c.min_area_px or any(cut and at for cut, at in zip(cut_sides, at_side)):
                continue
            boxes.append((max(u0 + s * x - pad, 0), max(v0 + s * y - pad, 0),
                          min(u0 + s * (x + w) + pad, width), min(v0 + s * (y + h) + pad, height)))
        return boxes

    def _search(self, bgr: np.ndarray, box: tuple[int, int, int, int], expected_area_px: float | None) -> Detection | None:
        """The best deck inside box (u0, v0, u1, v1) of the frame, at full resolution. A blob the box cuts
        (touching a side of it that is not the image's border) is no deck: it may be one seen only in part."""
        u0, v0, u1, v1 = box
        height, width = bgr.shape[:2]
        hsv = cv2.cvtColor(np.ascontiguousarray(bgr[v0:v1, u0:u1]), cv2.COLOR_BGR2HSV)
        red = self._red(hsv)
        if self._open_kernel is not None:
            # Drops red specks (a noisy or textured frame would give thousands of blobs) yet keeps
            # the straight sides of a large convex blob exactly: every edge pixel lies in some inner square.
            red = cv2.morphologyEx(red, cv2.MORPH_OPEN, self._open_kernel)
        # Outlines, not connected-component labels: on a mostly empty mask this is ~30x faster.
        blobs, _ = cv2.findContours(red, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        areas = [cv2.contourArea(b) for b in blobs]
        largest = sorted(range(len(blobs)), key=areas.__getitem__, reverse=True)[: self.config.max_blobs]
        cut_sides = (u0 > 0, v0 > 0, u1 < width, v1 < height)
        best, best_key = None, None
        for i in largest:
            if areas[i] < self.config.min_area_px:
                break
            bx, by, bw, bh = cv2.boundingRect(blobs[i])
            at_side = (bx <= 0, by <= 0, bx + bw >= red.shape[1], by + bh >= red.shape[0])
            if any(cut and at for cut, at in zip(cut_sides, at_side)):
                continue
            for candidate in self._blob_candidates(hsv, red, blobs[i], expected_area_px, (u0, v0), (width, height),
                                                   alone=len(blobs) == 1):
                key = _preference(candidate, expected_area_px)
                if best_key is None or key > best_key:
                    best, best_key = candidate, key
        return best

    # ---- one red blob ---------------------------------------------------

    def _blob_candidates(self, hsv, red, blob, expected_area_px, origin=(0, 0), image_size=None, alone=False):
        """Detections for the deck-top-level parts of one red blob of a region whose top-left is origin (u, v)
        in the image of image_size (width, height); alone: the blob is the region's only one."""
        roi, (x0, y0) = self._roi(cv2.boundingRect(blob), red.shape[1], red.shape[0])
        if alone:
            blob_mask = red[roi]
        else:
            # The blob's own pixels (holes filled): another blob may share the box.
            inside = np.zeros(red[roi].shape, np.uint8)
            cv2.drawContours(inside, [blob], 0, _MASK_ON, cv2.FILLED, offset=(-x0, -y0))
            blob_mask = cv2.bitwise_and(red[roi], inside)
        width, height = image_size or (red.shape[1], red.shape[0])
        offset = (x0 + origin[0], y0 + origin[1])
        found = False
        for top in self._tops(hsv[roi], blob_mask):
            for detection in self._parts(top, offset, width, height, expected_area_px):
                found = True
                yield detection
            if found:
                return

    def _two_level(self, hsv: np.ndarray, mask: np.ndarray | None = None) -> int | None:
        """Otsu's threshold on the value of hsv's pixels (within mask) if they are clearly of two brightness levels
        and split_shaded_sides is on (see DetectionConfig), else None."""
        c = self.config
        if not c.split_shaded_sides:
            return None
        threshold, separation, contrast = _otsu_u8(cv2.calcHist([hsv], [2], mask, [256], [0, 256]).ravel())
        return threshold if separation >= c.split_min_separation and contrast >= c.split_min_contrast else None

    def _tops(self, hsv, blob_mask):
        """The deck top's pixels in a blob: first with the shaded sides split off (if that split is clean), then
        the whole blob, for a split that found no deck (say a ring of compressed edge pixels split from the
        top: the split must not depend on how one renderer draws decks)."""
        threshold = self._two_level(hsv, blob_mask)
        if threshold is not None:
            # Value > threshold on the value plane alone: half the time of an inRange on all three.
            brighter = cv2.threshold(cv2.extractChannel(hsv, 2), threshold, _MASK_ON, cv2.THRESH_BINARY)[1]
            yield cv2.bitwise_and(blob_mask, brighter)
        yield blob_mask

    def _parts(self, top, offset, width, height, expected_area_px):
        c = self.config
        parts, _ = cv2.findContours(top, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        for part in parts:
            px, py, pw, ph = cv2.boundingRect(part)
            touches = (
                offset[0] + px <= c.border_margin_px,
                offset[1] + py <= c.border_margin_px,
                offset[0] + px + pw - 1 >= width - 1 - c.border_margin_px,
                offset[1] + py + ph - 1 >= height - 1 - c.border_margin_px,
            )
            if all(touches) or cv2.contourArea(part) < c.min_area_px:
                continue
            mask, area = _filled(top, part)
            if any(touches):
                detection = self._clipped(mask, part, area, offset, expected_area_px)
            else:
                detection = self._whole(mask, area, offset, expected_area_px)
                if c.separate_merged and (detection is None or detection.confidence < c.separate_below_confidence):
                    piece = max(self._pieces(mask, part, offset, width, height, expected_area_px),
                                key=lambda d: d.confidence, default=None)
                    if piece is not None and piece.confidence >= c.separate_min_confidence:
                        detection = piece
            if detection is not None:
                yield detection

    def _pieces(self, mask, part, offset, width, height, expected_area_px):
        """Deck detections among the pieces of a whole blob cut between each pair of its deepest concave
        points A, B. Where a deck and a red thing touching it meet, their outlines cross at two such points.
        With the deck's side flush against the thing, the cut A-B is that side; with a corner of the deck
        over the thing, the deck's two sides from A and B run on inside the blob to that corner C, where
        their lines meet: the cut A-C-B. Each arc of the outline between A and B gives its own C (from its
        own edges at A and B), and the pieces of every cut are tried."""
        c = self.config
        poly = cv2.approxPolyDP(part, max(2.0, 0.01 * cv2.arcLength(part, True)), True)
        try:
            defects = cv2.convexityDefects(poly, cv2.convexHull(poly, returnPoints=False))
        except cv2.error:                         # a self-touching outline: OpenCV refuses its hull's order
            return
        if defects is None:
            return
        defects = defects.reshape(-1, 4)          # start, end, farthest point (indices into poly), depth
        _, _, w, h = cv2.boundingRect(part)
        depth_px = defects[:, 3] / 256.0          # fixed point, 8 fractional bits
        deep = np.flatnonzero(depth_px >= c.separate_min_depth * max(w, h))
        corners = sorted(int(k) for k in defects[deep[np.argsort(-depth_px[deep])][:_MAX_CUT_POINTS], 2])
        pts = _pairs(poly.reshape(-1, 2))
        n = len(pts)
        for i in range(len(corners)):
            for j in range(i + 1, len(corners)):
                ia, ib = corners[i], corners[j]
                a, b = pts[ia], pts[ib]
                cuts = [[a, b]]
                # The arc from A forwards to B, and the one from B forwards to A (around the end).
                for a_along, b_along in ((pts[(ia + 1) % n], pts[ib - 1]), (pts[ia - 1], pts[(ib + 1) % n])):
                    corner = _meet_beyond(a, a_along, b, b_along)
                    if corner is not None:
                        cuts.append([a, corner, b])
                for cut_line in cuts:
                    yield from self._whole_pieces(_cut(mask, cut_line), offset, width, height, expected_area_px)

    def _whole_pieces(self, cut, offset, width, height, expected_area_px):
        c = self.config
        pieces, _ = cv2.findContours(cut, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        if len(pieces) < 2:
            return
        for piece in pieces:
            if cv2.contourArea(piece) < c.min_area_px:
                continue
            detection = self._whole(*_filled(cut, piece), offset, expected_area_px)
            if detection is not None:
                yield detection

    def _roi(self, rect, width, height) -> tuple[tuple[slice, slice], tuple[int, int]]:
        """The blob's bounding box grown by the blur/Canny margin (clamped to the image), and its top-left (u, v)."""
        x, y, w, h = rect
        x0, y0 = max(x - self._pad_px, 0), max(y - self._pad_px, 0)
        x1, y1 = min(x + w + self._pad_px, width), min(y + h + self._pad_px, height)
        return (slice(y0, y1), slice(x0, x1)), (x0, y0)

    def _whole(self, mask, area, offset, expected_area_px) -> Detection | None:
        """A blob clear of the border: fit the quadrilateral, check the shape, take the centroid."""
        c = self.config
        if self._lens is not None and c.method == "contours":
            return self._whole_through_lens(mask, area, offset, expected_area_px)
        if expected_area_px is not None and not 1.0 / c.area_tolerance <= area / expected_area_px <= c.area_tolerance:
            return None
        blurred = cv2.GaussianBlur(mask, (c.blur_kernel_px, c.blur_kernel_px), c.blur_sigma_px)
        fit = _fit_by_contour(blurred, c) if c.method == "contours" else _fit_by_hough(blurred, mask, c)
        if fit is None:
            return None
        return self._quadrilateral(fit, area, area, offset, expected_area_px)

    def _whole_through_lens(self, mask, area, offset, expected_area_px) -> Detection | None:
        """_whole in the undistorted image: the outline undistorted, then fitted, checked (the area too: the
        expected area is a pinhole camera's) and measured there; corners and centre distorted back."""
        c = self.config
        K, dist = self._lens
        blurred = cv2.GaussianBlur(mask, (c.blur_kernel_px, c.blur_kernel_px), c.blur_sigma_px)
        outline = _outline(blurred)
        if outline is None:
            return None
        points = outline.reshape(-1, 1, 2).astype(np.float64) + offset
        straight = cv2.undistortPoints(points, K, dist, P=K).reshape(-1, 2)
        outline_f32 = straight.astype(np.float32)         # what contourArea and approxPolyDP take
        straight_area = cv2.contourArea(outline_f32)
        if expected_area_px is not None and not (
                1.0 / c.area_tolerance <= straight_area / expected_area_px <= c.area_tolerance):
            return None
        fit = _quadrilateral_of(outline_f32, straight, c)
        if fit is None:
            return None
        found = self._quadrilateral(fit, straight_area, area, (0.0, 0.0), expected_area_px)
        if found is None:
            return None
        back = _distort_points([found.centroid_px, *found.corners_px], K, dist)
        return replace(found, centroid_px=back[0], corners_px=tuple(back[1:]))

    def _quadrilateral(self, fit, shape_area, mask_area, offset, expected_area_px) -> Detection | None:
        """A detection from a fitted quadrilateral whose mask is shape_area (in the fit's pixels) and mask_area
        (in the image's), if it is a deck's shape."""
        c = self.config
        corners = order_clockwise(fit)
        shape_score = _shape_score(corners, shape_area, c)
        if shape_score is None:
            return None
        centroid = _diagonal_crossing(corners) if c.centroid == "diagonals" else _polygon_centroid(corners)
        if centroid is None:
            return None
        return Detection(
            centroid_px=(centroid[0] + offset[0], centroid[1] + offset[1]),
            corners_px=_shifted(corners, offset),
            area_px=mask_area,
            confidence=shape_score * _area_agreement(shape_area, expected_area_px, c),
            clipped=False,
            method=c.method,
        )

    def _clipped(self, mask, outline, area, offset, expected_area_px) -> Detection | None:
        """A blob cut by the border: keep it if convex, report the visible part."""
        c = self.config
        if expected_area_px is not None and area > expected_area_px * c.area_tolerance:
            return None
        solidity = area / max(cv2.contourArea(cv2.convexHull(outline)), 1.0)
        if c.require_convex and solidity < c.min_fill_ratio:
            return None
        m = cv2.moments(mask, binaryImage=True)
        centroid = (m["m10"] / m["m00"], m["m01"] / m["m00"])
        box = order_clockwise(cv2.boxPoints(cv2.minAreaRect(outline)).astype(float))
        visible = cv2.approxPolyDP(outline, c.approx_epsilon_frac * cv2.arcLength(outline, True), True)
        # Only "not larger than expected" can be checked: a visible part is smaller than the deck.
        too_large = expected_area_px is not None and area > expected_area_px
        agreement = _area_agreement(area, expected_area_px, c) if too_large else 1.0
        return Detection(
            centroid_px=(centroid[0] + offset[0], centroid[1] + offset[1]),
            corners_px=_shifted(box, offset),
            area_px=area,
            confidence=min(solidity, 1.0) * agreement * c.clipped_confidence_scale,
            clipped=True,
            method=c.method,
            visible_px=_shifted(visible.reshape(-1, 2), offset),
        )


# ---- quadrilateral fitting ------------------------------------------------


def _fit_by_contour(blurred: np.ndarray, c: DetectionConfig) -> list[tuple[float, float]] | None:
    """Published-code route: outline of the re-thresholded blurred mask, approxPolyDP to 4, sides refined."""
    outline = _outline(blurred)
    if outline is None:
        return None
    return _quadrilateral_of(outline, outline.reshape(-1, 2), c)


def _outline(blurred: np.ndarray) -> np.ndarray | None:
    """The largest outer contour of the re-thresholded blurred mask (every pixel of it), or None."""
    _, binary = cv2.threshold(blurred, _MASK_ON // 2, _MASK_ON, cv2.THRESH_BINARY)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    return contours[0] if len(contours) == 1 else max(contours, key=cv2.contourArea)


def _quadrilateral_of(outline: np.ndarray, points: np.ndarray, c: DetectionConfig) -> list[tuple[float, float]] | None:
    """approxPolyDP of the outline to 4 vertices, its sides then re-fitted to the outline's points (N x 2)."""
    approx = cv2.approxPolyDP(outline, c.approx_epsilon_frac * cv2.arcLength(outline, True), True)
    if len(approx) != 4:
        return None
    # Contour points are the centres of the outermost mask pixels, half a pixel inside the mask's edge.
    return _refine_sides(approx.reshape(4, 2), points, c, outward_px=0.5)


def _distort_points(points, K: np.ndarray, dist: np.ndarray) -> list[tuple[float, float]]:
    """Undistorted pixels (as cv2.undistortPoints with P=K gives them) back to the camera's own pixels."""
    uv1 = np.column_stack((np.asarray(points, float), np.ones(len(points))))
    rays = uv1 @ np.linalg.inv(K).T
    projected, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)
    return [(float(u), float(v)) for u, v in projected.reshape(-1, 2)]


def _fit_by_hough(blurred: np.ndarray, mask: np.ndarray, c: DetectionConfig) -> list[tuple[float, float]] | None:
    """Paper route: Canny edges, HoughLinesP segments grouped into four sides, adjacent sides intersected.

    Grouping: each segment's outward normal (pointing away from the blob's
    centre) is compared with the square's four side normals, found as the
    length-weighted circular mean of 4 x normal angle (the four sides of a square
    are 90 deg apart, so 4 x angle folds them onto one direction). This stays
    right under the mild perspective of a tilted camera, where opposite sides
    are not parallel, and needs no guess of how many segments a side breaks into.
    """
    edges = cv2.Canny(blurred, c.canny_low, c.canny_high)
    segments = cv2.HoughLinesP(
        edges,
        c.hough_rho_px,
        c.hough_theta_rad,
        c.hough_threshold,
        minLineLength=c.hough_min_line_length_px,
        maxLineGap=c.hough_max_line_gap_px,
    )
    if segments is None or len(segments) < 4:
        return None
    seg = segments.reshape(-1, 4).astype(float)
    a, b = seg[:, :2], seg[:, 2:]
    length = np.hypot(*(b - a).T)
    m = cv2.moments(mask, binaryImage=True)
    centre = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
    direction = (b - a) / length[:, None]
    normal = np.column_stack((-direction[:, 1], direction[:, 0]))
    outward = np.sign(np.sum(normal * (0.5 * (a + b) - centre), axis=1))
    normal *= np.where(outward == 0.0, 1.0, outward)[:, None]
    angle = np.arctan2(normal[:, 1], normal[:, 0])
    phase = math.atan2(np.sum(length * np.sin(4.0 * angle)), np.sum(length * np.cos(4.0 * angle))) / 4.0
    steps = (angle - phase) / (math.pi / 2.0)
    side = np.round(steps).astype(int) % 4
    deviation = np.abs(steps - np.round(steps)) * (math.pi / 2.0)
    lines = []
    for k in range(4):
        members = (side == k) & (deviation <= c.hough_side_angle_tol_rad)
        if not members.any():
            return None
        points = np.concatenate((a[members], b[members])) - centre
        weights = np.concatenate((length[members], length[members]))
        fitted = _tls_lines(points, weights[None, :])
        if fitted is None:
            return None
        lines.append(fitted[0])
    corners = _intersect_adjacent(lines)
    if corners is None:
        return None
    corners = _shifted(corners, (float(centre[0]), float(centre[1])))
    return _refine_sides(corners, _subpixel_edge_points(blurred, edges), c, outward_px=0.0)


def _subpixel_edge_points(blurred: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Canny edge pixels moved to the gradient-magnitude peak: N x 2 (u, v).

    The blurred binary mask's edge lies midway between two pixels, so the
    magnitudes there tie and Canny's non-maximum suppression always keeps the
    lower-index one: a -0.5 px shift of axis-aligned sides. A parabola through
    the magnitudes at the pixel and its two neighbours along the gradient's
    dominant axis puts the point back on the edge (Devernay 1995, sub-pixel
    non-maximum suppression).
    """
    img = blurred.astype(np.float32)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    magnitude = cv2.magnitude(gx, gy)
    ys, xs = np.nonzero(edges)
    along_u = np.abs(gx[ys, xs]) >= np.abs(gy[ys, xs])
    du, dv = along_u.astype(int), (~along_u).astype(int)
    h, w = magnitude.shape
    before = magnitude[np.clip(ys - dv, 0, h - 1), np.clip(xs - du, 0, w - 1)]
    here = magnitude[ys, xs]
    after = magnitude[np.clip(ys + dv, 0, h - 1), np.clip(xs + du, 0, w - 1)]
    curvature = before - 2.0 * here + after
    safe = np.where(curvature < 0.0, curvature, -1.0)
    offset = np.where(curvature < 0.0, np.clip(0.5 * (before - after) / safe, -0.5, 0.5), 0.0)
    return np.column_stack((xs + offset * du, ys + offset * dv))


def _refine_sides(corners, boundary: np.ndarray, c: DetectionConfig, outward_px: float) -> list[tuple[float, float]] | None:
    """Re-fit each side to the boundary points (N x 2) along it (trimmed at the rounded corners), move it
    outward_px away from the centre, and re-intersect. Each side's line is the total-least-squares fit (the
    major axis of its points' scatter, in closed form for 2 x 2).

    One matrix product gives every point's position along each side (0..1 between its corners, less 0.5)
    and its distance across it, and one more the moments of each side's points; the 4-vector arithmetic is
    in plain floats (numpy's per-call cost is most of the time on arrays this small)."""
    q = _pairs(corners)
    cu, cv = sum(u for u, _ in q) / 4.0, sum(v for _, v in q) / 4.0
    along_rows, across_rows = [], []          # flat: numpy reads one list of floats faster than nested ones
    for (u0, v0), (u1, v1) in zip(q, q[1:] + q[:1]):
        su, sv = u1 - u0, v1 - v0
        length2 = su * su + sv * sv
        if length2 < 4.0:
            return None
        length = math.sqrt(length2)
        along_rows += (su / length2, sv / length2, -(u0 * su + v0 * sv) / length2 - 0.5)
        across_rows += (-sv / length, su / length, (u0 * sv - v0 * su) / length)
    points = _homogeneous(boundary)
    inside = np.abs(np.array(along_rows + across_rows).reshape(8, 3) @ points) <= _side_limits(c)   # 8 x N
    lines = _tls_lines_h(points, (inside[:4] & inside[4:]).astype(float))
    if lines is None:
        return None
    sides = []
    for a, b, d in lines:
        if not a * cu + b * cv + d <= 0.0:      # normals outwards: the centre on the inner side of each line
            a, b, d = -a, -b, -d
        sides.append((a, b, d - outward_px))
    return _intersect_adjacent(sides)


_SIDE_LIMITS: dict[tuple[float, float], np.ndarray] = {}


def _side_limits(c: DetectionConfig) -> np.ndarray:
    """_refine_sides' bounds on |along - 0.5| (4 sides) and |across| (4 sides) as a column, built once per
    setting."""
    key = (c.side_fit_trim_frac, c.side_fit_inlier_px)
    if key not in _SIDE_LIMITS:
        _SIDE_LIMITS[key] = np.array((0.5 - key[0],) * 4 + (key[1],) * 4)[:, None]
    return _SIDE_LIMITS[key]


def _homogeneous(points: np.ndarray) -> np.ndarray:
    """N x 2 points as the 3 x N float rows x, y, 1: point by point in columns, so that numpy's loops run
    along the N points (along the 3 coordinates, each call costs several times more). For integer points
    such as a contour's, every product and sum of _tls_lines_h is an integer well under 2^53, so exact."""
    out = np.empty((3, len(points)))
    out[:2] = points.T
    out[2] = 1.0
    return out


def _tls_lines(points: np.ndarray, weights: np.ndarray) -> list[tuple[float, float, float]] | None:
    """K homogeneous lines (a, b, c), a x + b y + c = 0 with |(a, b)| = 1, each minimising the squared distances
    of the N points (N x 2, best near 0 unless integers) weighted by its row of weights (K x N); None if a row
    has fewer than two points' weight."""
    return _tls_lines_h(_homogeneous(points), weights)


_MOMENT_FACTORS = (np.array([2, 0, 1, 0, 1, 0]), np.array([2, 2, 2, 0, 1, 1]))  # (x, y, 1) -> 1, x, y, xx, yy, xy


def _tls_lines_h(points_h: np.ndarray, weights: np.ndarray) -> list[tuple[float, float, float]] | None:
    """_tls_lines on points given as 3 x N (rows x, y, 1; see _homogeneous): the scatter matrix's major axis,
    closed form for 2 x 2, from the weighted raw moments (1, x, y, xx, yy, xy) of each row of weights, one
    matrix product for all. (Six moments, as many columns as ever: BLAS sums in an order that depends on
    the shape, and non-integer points such as Canny's sub-pixel ones would then come out a bit apart.)"""
    products = points_h[_MOMENT_FACTORS[0]] * points_h[_MOMENT_FACTORS[1]]
    lines = []
    for n, sx, sy, sxx, syy, sxy in (weights @ products.T).tolist():
        if n < 2.0:
            return None
        mx, my = sx / n, sy / n
        theta = 0.5 * math.atan2(2.0 * (sxy - sx * my), (sxx - sx * mx) - (syy - sy * my))
        a, b = -math.sin(theta), math.cos(theta)
        lines.append((a, b, -(a * mx + b * my)))
    return lines


def _intersect_adjacent(lines) -> list[tuple[float, float]] | None:
    """Corner i = side i x side i+1 (sides in order around the polygon); None if two are near parallel."""
    corners = []
    for i in range(4):
        x, y, w = _cross3(lines[i], lines[(i + 1) % 4])
        if abs(w) < 1e-6:
            return None
        corners.append((x / w, y / w))
    return corners


# ---- quadrilateral geometry -------------------------------------------------


def order_clockwise(corners) -> list[tuple[float, float]]:
    """Clockwise on screen (v points down, so that is increasing atan2(v, u)), from the smallest u + v."""
    pts = _pairs(corners)
    cu, cv = sum(u for u, _ in pts) / len(pts), sum(v for _, v in pts) / len(pts)
    pts.sort(key=lambda q: math.atan2(q[1] - cv, q[0] - cu))
    first = min(range(len(pts)), key=lambda i: pts[i][0] + pts[i][1])
    return pts[first:] + pts[:first]


def _shape_score(corners: list[tuple[float, float]], area_px: float, c: DetectionConfig) -> float | None:
    """fill / side ratio in 0..1 for a square-enough quadrilateral, None if it is not one (plain floats: four
    points are far cheaper in Python than in numpy)."""
    pts = corners
    edges = [(pts[(i + 1) % 4][0] - pts[i][0], pts[(i + 1) % 4][1] - pts[i][1]) for i in range(4)]
    turns = [edges[i][0] * edges[(i + 1) % 4][1] - edges[i][1] * edges[(i + 1) % 4][0] for i in range(4)]
    if c.require_convex and not (all(t > 0.0 for t in turns) or all(t < 0.0 for t in turns)):
        return None
    sides = [math.hypot(*e) for e in edges]
    diagonals = (math.dist(pts[0], pts[2]), math.dist(pts[1], pts[3]))
    if min(sides) <= 0.0 or min(diagonals) <= 0.0:
        return None
    side_ratio = max(sides) / min(sides)
    if side_ratio > c.max_side_ratio or max(diagonals) / min(diagonals) > c.max_diagonal_ratio:
        return None
    quad_area = polygon_area(corners)
    fill = min(area_px / quad_area, quad_area / area_px) if quad_area > 0.0 else 0.0
    if fill < c.min_fill_ratio:
        return None
    return fill / side_ratio


def polygon_area(poly) -> float:
    """The shoelace formula, for an N x 2 array or a list of pairs."""
    pts = _pairs(poly)
    return 0.5 * abs(sum(u0 * v1 - u1 * v0 for (u0, v0), (u1, v1) in zip(pts, pts[1:] + pts[:1])))


def _polygon_centroid(pts: list[tuple[float, float]]) -> tuple[float, float] | None:
    """First-order moment of area over area (Algorithm 1, step 9), by the shoelace formula."""
    twice_area = cu = cv = 0.0
    for (u0, v0), (u1, v1) in zip(pts, pts[1:] + pts[:1]):
        cross = u0 * v1 - u1 * v0
        twice_area += cross
        cu += (u0 + u1) * cross
        cv += (v0 + v1) * cross
    if abs(twice_area) < 1e-9:
        return None
    return cu / (3.0 * twice_area), cv / (3.0 * twice_area)


def _diagonal_crossing(corners: list[tuple[float, float]]) -> tuple[float, float] | None:
    """Where corner 0-2 meets corner 1-3: the projection of a planar square's centre under any perspective."""
    h = [(u, v, 1.0) for u, v in corners]
    x, y, w = _cross3(_cross3(h[0], h[2]), _cross3(h[1], h[3]))
    if abs(w) < 1e-9:
        return None
    return x / w, y / w


def _area_agreement(area_px: float, expected_area_px: float | None, c: DetectionConfig) -> float:
    if expected_area_px is None:
        return 1.0
    return max(0.0, 1.0 - abs(math.log(area_px / expected_area_px)) / math.log(c.area_tolerance))


# ---- small helpers ----------------------------------------------------------


def box_around(detection: Detection, grow: float, margin_px: float = 0.0) -> tuple[float, float, float, float]:
    """The detection's corners' bounding box (u0, v0, u1, v1) grown by grow of its size, and at least margin_px."""
    us, vs = zip(*detection.corners_px)
    u0, v0, u1, v1 = min(us), min(vs), max(us), max(vs)
    g = max(grow * max(u1 - u0, v1 - v0), margin_px)
    return u0 - g, v0 - g, u1 + g, v1 + g


def worthwhile_box(box, width: int, height: int, min_side_px: int) -> tuple[int, int, int, int] | None:
    """A search box clamped to the image, or None when there is none, it is too small, or it is so large that
    searching it first costs more than it saves (over _ROI_WORTH_SHARE of the frame)."""
    if box is None:
        return None
    u0, v0 = max(int(box[0]), 0), max(int(box[1]), 0)
    u1, v1 = min(int(box[2]), width), min(int(box[3]), height)
    if u1 - u0 > min_side_px and v1 - v0 > min_side_px and (u1 - u0) * (v1 - v0) < _ROI_WORTH_SHARE * width * height:
        return u0, v0, u1, v1
    return None


def _sample(bgr: np.ndarray, u0: int, v0: int, cols: int, rows: int) -> np.ndarray:
    """Every _SAMPLE_STEP-th pixel of every _SAMPLE_STEP-th row from (u0, v0), cols x rows of them: INTER_NEAREST
    at an exact integer ratio takes source pixel s * x, a sample without averaging."""
    s = _SAMPLE_STEP
    return cv2.resize(bgr[v0:v0 + s * rows, u0:u0 + s * cols], (cols, rows), interpolation=cv2.INTER_NEAREST)


def is_bgr8(frame: object) -> bool:
    return (
        isinstance(frame, np.ndarray)
        and frame.dtype == np.uint8
        and frame.ndim == 3
        and frame.shape[2] == 3
        and frame.shape[0] >= 2
        and frame.shape[1] >= 2
    )


def _otsu_u8(counts: np.ndarray) -> tuple[int, float, float]:
    """Otsu's threshold t of uint8 values given as their 256-bin histogram (classes <= t and > t), the
    classes' separation and contrast.

    Separation = (median_high - median_low) / mean of the classes' median absolute
    deviations: medians, because the anti-aliased rim pixels (red mixed with the
    ground) form a long dark tail that would inflate a standard deviation. A
    single Gaussian level scores ~3.3, a uniform ramp ~3.9. Contrast =
    (median_high - median_low) / median_high, which stays small when a
    saturated top is split in its own noise.
    """
    # In float64 from the start (numpy's mixed-type loops cost more than the cast), and np.add.accumulate is
    # np.cumsum without its dispatch.
    counts = counts.astype(float)
    cum_levels = np.add.accumulate(counts)
    total = float(cum_levels[-1])
    if not total > 0.0:
        return 255, 0.0, 0.0
    # Between-class variance times total^4 (the same argmax): (mean_all w - mean_low-sum)^2 / (w (1 - w)).
    level_sum = np.add.accumulate(counts * _LEVELS)
    gap = float(level_sum[-1]) * cum_levels - level_sum * total
    t = int(np.argmax(gap * gap / np.maximum(cum_levels * (total - cum_levels), 1.0)))   # 0 where a class is empty
    cum = cum_levels.tolist()             # the rest in plain floats (exact: counts are integers)
    n_low = cum[t]
    if not 0.0 < n_low < total:
        return 255, 0.0, 0.0  # a single value: nothing to split
    half_low, half_high = 0.5 * n_low, 0.5 * (total - n_low)
    # A class's median: the first level with half of it at or under it.
    median_low, median_high = bisect.bisect_left(cum, half_low), bisect.bisect_left(cum, n_low + half_high)
    mad_low, mad_high = _mad(cum, median_low, 0, t, half_low), _mad(cum, median_high, t + 1, 255, half_high)
    spread = median_high - median_low
    # Integer levels: a MAD of 0 means "under one level", not "exact".
    return t, spread / max(0.5 * (mad_low + mad_high), 0.5), spread / max(median_high, 1.0)


def _mad(cum: list[float], median: int, lo: int, hi: int, half: float) -> int:
    """The median absolute deviation of the class of levels lo..hi (inclusive) of a cumulative histogram: the
    least d with half the class within d of its median (as many steps as the MAD, which is small; the window
    clamped to the class by comparisons, as min and max calls cost more than the step itself)."""
    below_class = cum[lo - 1] if lo > 0 else 0.0
    d = 0
    while True:
        a, b = median - d, median + d
        if (cum[b] if b < hi else cum[hi]) - (cum[a - 1] if a > lo else below_class) >= half:
            return d
        d += 1


def _meet_beyond(a, a_along, b, b_along) -> tuple[float, float] | None:
    """Where the line from a_along through a, carried on beyond a, meets the one from b_along through b carried
    on beyond b; None if they are near parallel or meet behind either point."""
    du, dv = a[0] - a_along[0], a[1] - a_along[1]
    eu, ev = b[0] - b_along[0], b[1] - b_along[1]
    det = du * ev - dv * eu
    if abs(det) < 1e-6 * math.hypot(du, dv) * math.hypot(eu, ev):
        return None
    wu, wv = b[0] - a[0], b[1] - a[1]
    s, t = (wu * ev - wv * eu) / det, (wu * dv - wv * du) / det    # a + s d = b + t e
    return (a[0] + s * du, a[1] + s * dv) if s > 0.0 and t > 0.0 else None


def _filled(like: np.ndarray, outline: np.ndarray) -> tuple[np.ndarray, float]:
    """A mask the size of like with the outline filled (holes and all), and its pixel count."""
    mask = np.zeros(like.shape, np.uint8)     # not zeros_like: its Python wrapper costs more than the fill
    cv2.drawContours(mask, [outline], 0, _MASK_ON, cv2.FILLED)
    return mask, float(cv2.countNonZero(mask))


def _cut(mask: np.ndarray, polyline: list[tuple[float, float]]) -> np.ndarray:
    """The mask with the polyline cleared, 4-connected (no 8-connected path crosses it) and carried on two
    pixels past its ends, so that the pieces on either side come apart."""
    (u0, v0), (u1, v1) = polyline[0], polyline[1]
    (w0, x0), (w1, x1) = polyline[-1], polyline[-2]
    first, last = math.hypot(u0 - u1, v0 - v1), math.hypot(w0 - w1, x0 - x1)
    ends = [(u0 + 2.0 * (u0 - u1) / max(first, 1e-9), v0 + 2.0 * (v0 - v1) / max(first, 1e-9))]
    ends += polyline[1:-1]
    ends += [(w0 + 2.0 * (w0 - w1) / max(last, 1e-9), x0 + 2.0 * (x0 - x1) / max(last, 1e-9))]
    cut = mask.copy()
    cv2.polylines(cut, [np.round(np.array(ends)).astype(np.int32).reshape(-1, 1, 2)], False, 0, 1, cv2.LINE_4)
    return cut


def _cross3(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    """Cross product of homogeneous 3-vectors (line through two points, or meet of two lines); np.cross is 10x slower."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _preference(d: Detection, expected_area_px: float | None) -> tuple[bool, float]:
    """Which of two detections is the deck: a whole one before a clipped one, then the more confident with an
    expected area, else the larger (the deck stands above the ground, so it looks larger than red things on it)."""
    return not d.clipped, d.area_px if expected_area_px is None else d.confidence


def _pairs(points) -> list[tuple[float, float]]:
    """An N x 2 array or a sequence of pairs as a list of (u, v) plain floats: numpy's per-call cost is most of
    the time on a handful of points."""
    return [(float(u), float(v)) for u, v in (points.tolist() if isinstance(points, np.ndarray) else points)]


def _shifted(points, offset: tuple[float, float]) -> tuple[tuple[float, float], ...]:
    """Points (an N x 2 array or pairs) moved by offset (u, v)."""
    ou, ov = offset
    return tuple((u + ou, v + ov) for u, v in _pairs(points))
