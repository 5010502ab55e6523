"""Finds the deck by its fiducial markers: two AprilTag 36h11 tags, their pose from solvePnP.

The marker deck (as ``sitl_mock.sim.platform`` draws it) keeps its red top and
carries two tags on a white panel: a small one at the deck's centre and a
large one beside it (not inside: a tag drawn inside a 36h11 tag destroys its
error correction). The large tag is read from the tracking height; the small
one stays whole in the view down to the last 0.3 m, where the camera, 0.15 m
ahead of the body, looks at the deck's middle whatever the heading.

Deck frame: x forward, y right (the deck's own heading), z down, origin at
the centre of the top. A tag is drawn upright with its top towards the deck's
forward, so OpenCV's corner order (the tag image's top-left, top-right,
bottom-right, bottom-left) is, in the deck frame, (+h, -h), (+h, +h),
(-h, +h), (-h, -h) around its centre.

From every tag in view, solvePnP (IPPE, planar) gives the deck's pose in the
camera frame: the deck centre's pixel (projected, so it is exact under
perspective and needs no height), the deck's corners (also those out of
view), the deck centre's position in the camera frame (the height without a
rangefinder, once the attitude says which way is down: one small tag's own
tilt is poorly determined, its direction and range are not) and a point ahead
of the centre, from which the deck's heading follows over the whole circle
(the tags are not symmetric as the square is).

``FusedDetector`` asks for both: the colour blob is taken only where a tag
confirms it, so a red tarp never becomes the deck. Pure: a frame in, a
``Detection`` or None out.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from companion.core.detection import (Detection, PlatformDetector, box_around, is_bgr8, order_clockwise, polygon_area,
                                      worthwhile_box)
from companion.core.geometry import CameraModel

DICTIONARIES = {"apriltag_36h11": cv2.aruco.DICT_APRILTAG_36h11}


@dataclass(frozen=True)
class MarkerConfig:
    """The deck's tags: ids, sizes (black border's outer edge, m) and centres (forward, right, m) on the top."""

    dictionary: str = "apriltag_36h11"
    large_id: int = 0
    large_size_m: float = 0.30
    large_centre_m: tuple[float, float] = (0.0, 0.24)
    small_id: int = 1
    small_size_m: float = 0.10
    small_centre_m: tuple[float, float] = (0.0, 0.0)
    # ArUco's adaptive threshold: one window and a contrast step. OpenCV's defaults (windows 3..23, constant 7)
    # take 17 ms a frame on textured grass here and find no more tags on the bench (sitl_mock.lab.bench_markers).
    threshold_window_px: int = 7
    threshold_constant: float = 15.0
    roi_grow: float = 0.5          # the search box around the last deck: its size grown by this share
    fused_max_offset: float = 0.15  # fused: the blob's centre within this share of the deck's size of the tags'

    def __post_init__(self) -> None:
        if self.dictionary not in DICTIONARIES:
            raise ValueError(f"dictionary: must be one of {tuple(DICTIONARIES)}, got {self.dictionary!r}")
        if self.large_id == self.small_id:
            raise ValueError(f"large_id and small_id must differ, both are {self.large_id}")
        if self.threshold_window_px < 3 or self.threshold_window_px % 2 == 0:
            raise ValueError(f"threshold_window_px: must be an odd integer >= 3, got {self.threshold_window_px}")
        for name in ("large_size_m", "small_size_m", "threshold_constant", "roi_grow", "fused_max_offset"):
            if not 0.0 < getattr(self, name) < math.inf:
                raise ValueError(f"{name}: must be a positive number, got {getattr(self, name)!r}")

    def object_corners(self) -> dict[int, np.ndarray]:
        """Each tag's four corners in the deck frame (4 x 3, z = 0), in OpenCV's corner order."""
        out = {}
        for tag_id, (cx, cy), size in ((self.large_id, self.large_centre_m, self.large_size_m),
                                        (self.small_id, self.small_centre_m, self.small_size_m)):
            h = size / 2.0
            out[tag_id] = np.array([[cx + h, cy - h, 0.0], [cx + h, cy + h, 0.0],
                                    [cx - h, cy + h, 0.0], [cx - h, cy - h, 0.0]])
        return out


class MarkerDetector:
    """The deck from its tags in one BGR frame; see the module docstring."""

    def __init__(self, config: MarkerConfig, camera: CameraModel, platform_size_m: float):
        self.config = config
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.adaptiveThreshWinSizeMin = params.adaptiveThreshWinSizeMax = config.threshold_window_px
        params.adaptiveThreshConstant = config.threshold_constant
        self._aruco = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(DICTIONARIES[config.dictionary]),
                                              params)
        self._objects = config.object_corners()
        self._K = camera.matrix()
        self._dist = np.array(camera.dist, float) if camera.dist else np.zeros(4)
        h = platform_size_m / 2.0
        # Projected: the centre, the four corners, and the point a quarter side ahead (Detection.forward_px).
        self._deck = np.array([[0.0, 0.0, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0], [-h, -h, 0.0],
                               [h / 2.0, 0.0, 0.0]])

    def detect(self, bgr_frame: np.ndarray, expected_area_px: float | None = None,
               search_box: tuple[int, int, int, int] | None = None) -> Detection | None:
        """The deck from the tags in search_box (u0, v0, u1, v1) if it holds one, else in the whole frame."""
        if not is_bgr8(bgr_frame):
            return None
        gray = cv2.cvtColor(bgr_frame, cv2.COLOR_BGR2GRAY)
        box = worthwhile_box(search_box, gray.shape[1], gray.shape[0], min_side_px=16)
        if box is not None:
            u0, v0, u1, v1 = box
            found = self._from_tags(gray[v0:v1, u0:u1], (u0, v0))
            if found is not None:
                return found
        return self._from_tags(gray, (0, 0))

    def _from_tags(self, gray: np.ndarray, origin: tuple[int, int]) -> Detection | None:
        corners, ids, _ = self._aruco.detectMarkers(np.ascontiguousarray(gray))
        if ids is None:
            return None
        obj, img = [], []
        for tag_corners, tag_id in zip(corners, ids.ravel()):
            if int(tag_id) in self._objects:
                obj.append(self._objects[int(tag_id)])
                img.append(tag_corners.reshape(4, 2) + np.asarray(origin, float))
        if not obj:
            return None
        obj_pts, img_pts = np.concatenate(obj), np.concatenate(img)
        ok, rvec, tvec = cv2.solvePnP(obj_pts, img_pts, self._K, self._dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            return None
        t = tvec.ravel()
        if not t[2] > 0.0:
            return None
        projected, _ = cv2.projectPoints(self._deck, rvec, tvec, self._K, self._dist)
        projected = projected.reshape(-1, 2)
        corners_px = order_clockwise(projected[1:5])
        return Detection(
            centroid_px=(float(projected[0, 0]), float(projected[0, 1])),
            corners_px=tuple((float(u), float(v)) for u, v in corners_px),
            area_px=polygon_area(corners_px),
            confidence=1.0,
            clipped=False,
            method="marker",
            forward_px=(float(projected[5, 0]), float(projected[5, 1])),
            deck_cam_m=(float(t[0]), float(t[1]), float(t[2])),
        )

class FusedDetector:
    """Colour and tags together: the colour blob where a tag confirms it (its sub-pixel centre, with the tags'
    height and heading), the tags alone where the blob is clipped or missing, nothing without a tag."""

    def __init__(self, colour: PlatformDetector, marker: MarkerDetector):
        self.colour, self.marker = colour, marker

    def detect(self, bgr_frame: np.ndarray, expected_area_px: float | None = None,
               search_box: tuple[int, int, int, int] | None = None) -> Detection | None:
        tags = self.marker.detect(bgr_frame, search_box=search_box)
        if tags is None:
            return None
        blob = self.colour.detect(bgr_frame, expected_area_px, box_around(tags, self.marker.config.roi_grow))
        if blob is None or blob.clipped:
            return tags
        side_px = math.sqrt(max(tags.area_px, 1.0))
        offset = math.hypot(blob.centroid_px[0] - tags.centroid_px[0], blob.centroid_px[1] - tags.centroid_px[1])
        if offset > self.marker.config.fused_max_offset * side_px:
            return tags
        return replace(blob, method="fused", forward_px=tags.forward_px, deck_cam_m=tags.deck_cam_m)
