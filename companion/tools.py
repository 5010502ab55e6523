"""Frames for the offline tools (`companion detect`, `companion calibrate`), and the detect tool's pictures.

The tools read a camera, a video file, a stream URL or a folder of images
through OpenCV alone. The flight program's camera reader (with the simulator's
frame stream and timestamps on the autopilot's timeline) is a different job:
these tools only need pixels, in order.
"""
from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from companion.camera import GSTREAMER, CameraError, parse_camera_source
from companion.core.detection import Detection

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
SOURCE_FORMS = "a device (0, /dev/video0), a video file, a folder of images, or a stream URL (rtsp://...)"

_QUAD_BGR = (0, 255, 0)
_VISIBLE_BGR = (0, 215, 255)
_CENTROID_BGR = (255, 255, 0)
_SHIFT = 4                      # drawing at 1/16 pixel: corners are sub-pixel


class ToolError(Exception):
    """A tool's input or output cannot be used; the message says which and why."""


def quiet_opencv() -> None:
    """Silence OpenCV's and FFmpeg's own console messages: a failure is reported once, by us, in one line."""
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")     # AV_LOG_QUIET; read when a capture opens


class FrameSource:
    """BGR frames, in order, from a device, a video file, a stream URL or a folder of images."""

    def __init__(self, text: str):
        self.text = text
        self._capture: cv2.VideoCapture | None = None
        self._images: list[Path] = []
        path = Path(text)
        if text.startswith("sim:"):
            raise ToolError(f"camera {text!r}: the simulator's frame stream is read by `companion run` only; "
                            f"the tools take {SOURCE_FORMS}")
        if path.is_dir():
            self._images = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self._images:
                raise ToolError(f"camera {text!r}: no {'/'.join(IMAGE_SUFFIXES)} images in this folder")
            return
        if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
            self._images = [path]
            return
        try:
            spec = parse_camera_source(text)        # the flight program's rules for the other forms
        except CameraError as exc:
            raise ToolError(str(exc)) from None
        self._capture = cv2.VideoCapture(spec.target, cv2.CAP_GSTREAMER if spec.kind == GSTREAMER else cv2.CAP_ANY)
        if not self._capture.isOpened():
            raise ToolError(f"camera {text!r}: OpenCV cannot open it")

    def frames(self, limit: int) -> Iterator[np.ndarray]:
        """Up to limit frames; fewer if a file or folder ends first. ToolError if it gives none at all."""
        count = 0
        for frame in self._read():
            count += 1
            yield frame
            if count >= limit:
                return
        if count == 0:
            raise ToolError(f"camera {self.text!r}: opened, but it gave no frame")

    def _read(self) -> Iterator[np.ndarray]:
        for path in self._images:
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                raise ToolError(f"{path}: not an image OpenCV can read")
            yield image
        while self._capture is not None:
            ok, frame = self._capture.read()
            if not ok:
                return
            yield frame

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def prepare_folder(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ToolError(f"{path}: cannot create the folder: {exc.strerror}") from None


def write_png(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise ToolError(f"{path}: cannot write it")


def describe(index: int, detection: Detection | None) -> str:
    """One summary line for a frame."""
    if detection is None:
        return f"frame {index}: no deck"
    u, v = detection.centroid_px
    return (f"frame {index}: deck at ({u:.1f}, {v:.1f}) px, area {detection.area_px:.0f} px, "
            f"confidence {detection.confidence:.2f}, {detection.method}{', clipped' if detection.clipped else ''}")


def annotate(bgr: np.ndarray, detection: Detection | None) -> np.ndarray:
    """The frame with the detection drawn on it: quadrilateral, centroid, confidence and clipped flag."""
    out = bgr.copy()
    if detection is None:
        _label(out, "no deck")
        return out
    if detection.clipped:
        # corners_px of a clipped deck is the visible part's bounding rectangle; the outline says more.
        _polygon(out, detection.visible_px, _VISIBLE_BGR)
    else:
        _polygon(out, detection.corners_px, _QUAD_BGR)
    centre = tuple(int(round(c * (1 << _SHIFT))) for c in detection.centroid_px)
    cv2.circle(out, centre, 4 << _SHIFT, _CENTROID_BGR, 2, cv2.LINE_AA, _SHIFT)
    cv2.drawMarker(out, tuple(int(round(c)) for c in detection.centroid_px), _CENTROID_BGR, cv2.MARKER_CROSS, 14, 1)
    _label(out, f"conf {detection.confidence:.2f}  {detection.method}{'  CLIPPED' if detection.clipped else ''}")
    return out


def _polygon(image: np.ndarray, points, color) -> None:
    if len(points) < 2:
        return
    pts = np.round(np.asarray(points, dtype=float) * (1 << _SHIFT)).astype(np.int32)
    cv2.polylines(image, [pts], True, color, 2, cv2.LINE_AA, _SHIFT)


def _label(image: np.ndarray, text: str) -> None:
    # Dark outline under light text: readable on grass, asphalt and the red deck alike.
    for color, thickness in (((0, 0, 0), 4), ((255, 255, 255), 1)):
        cv2.putText(image, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, color, thickness, cv2.LINE_AA)
