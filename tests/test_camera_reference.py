"""The renderer draws what it drew before it was made faster: frames of fixed poses against a reference.

tests/data/camera_reference.npz holds, for each frame below, the mean and the standard deviation of every
16 x 16 block and channel (rounded to 8 bits), from the renderer as of commit 91294d4 (before the lockstep
speed work), but for the lens camera's, regenerated when the lens got its canvas (before, the 37 % of its
blocks that see beyond the pinhole image showed that image's border smeared outwards; every other block
was within 2 levels of 91294d4's). The means catch anything moved or recoloured (the deck, its sides, the border, the tags'
panel, a distractor, the sky, the ground's texture), the deviations any change of sharpness (the mip
level, the blur, the noise). Regenerate only for a change meant to alter the image, and say so:
`python tests/test_camera_reference.py` writes the file from the renderer on the path.

The reference is of the all-bilinear ground (`nearest_background: false`). The default samples the ground
away from the deck nearest-neighbour: its block means stay within 2 levels of the reference and its
deviations within 3 (pixels near the deck are the same: tests/test_camera.py).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from sitl_mock.sim.camera import CameraConfig, DownwardCamera, GroundDistractor
from sitl_mock.sim.platform import PlatformConfig, PlatformPose

REFERENCE = Path(__file__).parent / "data" / "camera_reference.npz"
BLOCK_PX = 16
CAMERAS = {
    "plain": (CameraConfig(noise_std=0.0), PlatformConfig()),
    "noisy": (CameraConfig(), PlatformConfig()),
    "asphalt_border_tarp": (CameraConfig(noise_std=0.0, ground_texture="asphalt",
                                         distractor=GroundDistractor(1.5, -1.0, 1.2, 0.4, aspect=2.0)),
                            PlatformConfig(border_m=0.1)),
    "tags_blur_light": (CameraConfig(noise_std=0.0, motion_blur_px=5.0, motion_blur_angle_deg=30.0, light_gain=0.8,
                                     white_balance_bgr=(1.0, 0.9, 1.1)), PlatformConfig(markers=True)),
    "lens_jpeg": (CameraConfig(distortion=(-0.2, 0.05, 0.001, 0.0), jpeg_quality=80), PlatformConfig()),
}
DECK = PlatformPose(north=2.0, east=-1.0, yaw=0.6)
# (north, east, down) of the body relative to the deck's top centre, roll, pitch, yaw: high (coarse mip
# levels), tracking height, low over the deck, beside it, tilted towards the horizon (sky), straight above.
POSES = (
    ((0.5, 0.3, -7.0), 0.05, -0.03, 0.2),
    ((-0.4, 0.6, -3.0), 0.12, 0.08, 2.0),
    ((0.1, -0.1, -0.8), -0.05, 0.1, 0.7),
    ((2.5, 0.5, -1.0), 0.0, 0.3, -1.2),
    ((1.0, 1.0, -4.0), math.radians(55.0), 0.1, 0.5),
    ((0.0, 0.0, -2.0), 0.0, 0.0, 0.6),
)


def reference_frames(nearest_background: bool = False):
    """(name, frame) for every camera and pose, the cameras seeded alike and fed the poses in order."""
    for name, (camera_config, platform) in CAMERAS.items():
        camera_config = dataclasses.replace(camera_config, nearest_background=nearest_background)
        camera = DownwardCamera(camera_config, platform, seed=7)
        for i, ((dn, de, dd), roll, pitch, yaw) in enumerate(POSES):
            p_world_body = [DECK.north + dn, DECK.east + de, -DECK.height_m + dd]
            yield f"{name}_{i}", camera.render(p_world_body, roll, pitch, yaw, DECK)


def block_stats(frame: np.ndarray) -> np.ndarray:
    h, w, c = frame.shape
    blocks = frame.reshape(h // BLOCK_PX, BLOCK_PX, w // BLOCK_PX, BLOCK_PX, c).astype(float)
    return np.stack([blocks.mean(axis=(1, 3)), blocks.std(axis=(1, 3))]).round().astype(np.uint8)


def test_frames_match_the_reference_block_by_block():
    reference = np.load(REFERENCE)
    names = []
    for name, frame in reference_frames():
        names.append(name)
        got, want = block_stats(frame).astype(int), reference[name].astype(int)
        # 1 level: rounding of the block statistics (an exact renderer gives 0 everywhere).
        assert np.abs(got - want).max() <= 1, name
    assert sorted(names) == sorted(reference.files)


def test_a_nearest_sampled_background_keeps_the_ground_s_look():
    reference = np.load(REFERENCE)
    for name, frame in reference_frames(nearest_background=True):
        if name.startswith("lens"):
            # The lens's corners replicate the pinhole image's border pixels, which differ in value.
            continue
        got, want = block_stats(frame).astype(int), reference[name].astype(int)
        assert np.abs(got[0] - want[0]).max() <= 2, name
        assert np.abs(got[1] - want[1]).max() <= 3, name


if __name__ == "__main__":
    np.savez_compressed(REFERENCE, **{name: block_stats(frame) for name, frame in reference_frames()})
    print(f"wrote {REFERENCE}")
