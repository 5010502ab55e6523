"""Camera calibration from chessboard views (Zhang's method, as OpenCV implements it).

`companion calibrate` feeds frames to a `BoardCollector`, which keeps the
frames where the whole board is found and that show it in a new place, then
`calibrate` solves for K and the distortion and `save_calibration` writes an
OpenCV FileStorage file (YAML or XML, by its extension). `load_calibration`
reads such a file back as the `CameraModel` the geometry uses, so a
calibrated camera replaces the field-of-view model of the config.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from companion.config_loader import ConfigError
from companion.core.geometry import CameraModel

MIN_VIEWS = 6                   # a few more than the minimum of Zhang's method, for a usable distortion estimate
MIN_MOVE_FRAC = 0.02            # a kept view's corners move this much (of the image diagonal) from every other
ROUGH_RMS_PX = 1.0              # above this reprojection error the calibration is suspect
FILE_SUFFIXES = (".yaml", ".yml", ".xml")
_FIND_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
_MAX_SUBPIX_HALF_WINDOW_PX = 11
_DIST_LENGTHS = (4, 5, 8, 12, 14)   # the distortion models OpenCV knows


class CalibrationError(Exception):
    """Calibration could not be done from the frames given."""


@dataclass(frozen=True)
class Board:
    """A chessboard: inner corners per row (cols) and per column (rows), as OpenCV counts them."""

    cols: int
    rows: int
    square_m: float

    def object_points(self) -> np.ndarray:
        """The corners on the board's plane (z = 0), metres, in the order findChessboardCorners gives them."""
        grid = np.zeros((self.cols * self.rows, 3), np.float32)
        grid[:, :2] = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2) * self.square_m
        return grid


@dataclass(frozen=True)
class Calibration:
    K: np.ndarray                   # 3x3
    dist: np.ndarray                # k1, k2, p1, p2, k3
    width: int
    height: int
    rms_px: float                   # reprojection error over all views
    views: int


def find_board(gray: np.ndarray, board: Board) -> np.ndarray | None:
    """The board's inner corners to sub-pixel accuracy (N x 1 x 2), or None if the whole board is not in view."""
    found, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows), flags=_FIND_FLAGS)
    if not found:
        return None
    corners = corners.reshape(-1, 1, 2)
    # The search window must stay inside one square, or it locks onto a neighbouring corner.
    spacing_px = float(np.min(np.linalg.norm(np.diff(corners.reshape(board.rows, board.cols, 2), axis=1), axis=-1)))
    half = int(np.clip(spacing_px * 0.4, 2, _MAX_SUBPIX_HALF_WINDOW_PX))
    return cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), _SUBPIX_CRITERIA).reshape(-1, 1, 2)


class BoardCollector:
    """Keeps up to `views` frames that show the whole board, each away from the views already kept:
    a camera staring at a still board gives many frames but one view, which calibrates nothing."""

    def __init__(self, board: Board, views: int):
        self.board = board
        self.views = views
        self.image_points: list[np.ndarray] = []
        self.size: tuple[int, int] | None = None        # width, height

    @property
    def full(self) -> bool:
        return len(self.image_points) >= self.views

    def add(self, bgr: np.ndarray) -> bool:
        """Look for the board in a frame; True if the frame was kept as a new view."""
        height, width = bgr.shape[:2]
        if self.size is None:
            self.size = (width, height)
        elif self.size != (width, height):
            raise CalibrationError(f"frame is {width}x{height}, earlier frames were {self.size[0]}x{self.size[1]}")
        corners = find_board(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), self.board)
        if corners is None:
            return False
        min_move_px = MIN_MOVE_FRAC * math.hypot(width, height)
        if any(np.mean(np.linalg.norm(corners - kept, axis=-1)) < min_move_px for kept in self.image_points):
            return False
        self.image_points.append(corners)
        return True


def calibrate(collector: BoardCollector) -> Calibration:
    """K and distortion from the views collected; CalibrationError if there are too few."""
    n = len(collector.image_points)
    if n < MIN_VIEWS:
        b = collector.board
        raise CalibrationError(f"only {n} view(s) of a {b.cols}x{b.rows} board found, need at least {MIN_VIEWS}: "
                               "the board must be whole in view, and --board counts inner corners")
    objects = [collector.board.object_points()] * n
    rms, K, dist, _, _ = cv2.calibrateCamera(objects, collector.image_points, collector.size, None, None)
    return Calibration(K, dist.ravel(), *collector.size, float(rms), n)


def save_calibration(path: Path, calibration: Calibration, board: Board) -> None:
    """Write an OpenCV FileStorage file; the suffix (.yaml, .yml, .xml) picks the format."""
    if path.suffix.lower() not in FILE_SUFFIXES:
        raise CalibrationError(f"{path}: the file name must end in {', '.join(FILE_SUFFIXES)}")
    if not path.parent.is_dir():
        raise CalibrationError(f"{path}: no such folder {path.parent}")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise CalibrationError(f"{path}: cannot write it")
    try:
        fs.write("camera_matrix", calibration.K)
        fs.write("distortion_coefficients", calibration.dist.reshape(1, -1))
        fs.write("image_width", calibration.width)
        fs.write("image_height", calibration.height)
        fs.write("rms", calibration.rms_px)
        fs.write("views", calibration.views)
        fs.write("board_cols", board.cols)
        fs.write("board_rows", board.rows)
        fs.write("square_size_m", board.square_m)
    finally:
        fs.release()


def load_calibration(path: str | Path, base: CameraModel | None = None) -> CameraModel:
    """The camera model of a calibration file: its size, K and distortion; the mounting from base.

    hfov is set to the pinhole field of view of K, so the model stays self-consistent.
    A missing or unusable file is a ConfigError naming the file and the key.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such calibration file")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):      # the bindings wrap a parse error in a SystemError
        fs = None
    if fs is None or not fs.isOpened():
        raise ConfigError(f"{path}: not an OpenCV calibration file (YAML or XML FileStorage)")
    try:
        K = _matrix(fs, "camera_matrix", path)
        dist = _matrix(fs, "distortion_coefficients", path).ravel()
        width, height = _int(fs, "image_width", path), _int(fs, "image_height", path)
    finally:
        fs.release()
    if K.shape != (3, 3) or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ConfigError(f"{path}: camera_matrix must be 3x3 with positive fx, fy, got {K.tolist()}")
    if dist.size not in _DIST_LENGTHS:
        raise ConfigError(f"{path}: distortion_coefficients has {dist.size} entries "
                          f"(allowed: {', '.join(map(str, _DIST_LENGTHS))})")
    try:
        return dataclasses.replace(base or CameraModel(), width=width, height=height,
                                   hfov_rad=2.0 * math.atan(width / (2.0 * K[0, 0])),
                                   K=tuple(float(v) for v in K.ravel()), dist=tuple(float(v) for v in dist))
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def _matrix(fs: cv2.FileStorage, key: str, path: Path) -> np.ndarray:
    node = fs.getNode(key)
    try:
        value = None if node.empty() else node.mat()
    except (cv2.error, SystemError):      # a node that is not a matrix
        value = None
    if not isinstance(value, np.ndarray) or not np.all(np.isfinite(value)):
        raise ConfigError(f"{path}: {key} is missing or not a matrix of numbers")
    return np.asarray(value, dtype=float)


def _int(fs: cv2.FileStorage, key: str, path: Path) -> int:
    node = fs.getNode(key)
    if not node.isInt() or node.real() <= 0:
        raise ConfigError(f"{path}: {key} is missing or not a positive integer")
    return int(node.real())
