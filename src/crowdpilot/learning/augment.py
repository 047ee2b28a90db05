"""The paper's augmentations (section IV): three-camera recovery labels and mirrored samples.

**Three-camera recovery.** A side camera sees the road as the centre camera would if the car were
shifted ``side_offset_m`` to that side and turned ``side_yaw_deg`` further towards it
(:class:`~crowdpilot.sim.scene.CameraRig`). Its label is the centre label plus the steering that
brings such a displaced car back onto the centre camera's line: pure pursuit to the point
``recovery_distance_m`` ahead on that line, converted to a steering angle by the car's bicycle
model. With the default rig (0.10 m, 30 degrees) and a 2 m recovery distance that is about
-10.2 degrees for the left camera (steer right) and +10.2 for the right one.

**Lighting** (not in the paper; off unless ``photometric > 0``): each sample's image gets its own
brightness and contrast factor from U[1 - s, 1 + s] and a colour cast (per-channel gains from
U[1 - s/3, 1 + s/3]), so that the unseen roads' evening sun or dim light are not new to the
policy; labels are unchanged.

**Mirroring.** A horizontally flipped image comes with the steering label negated plus Gaussian
noise (``flip_noise_deg``, the paper's "normal distribution noise"); speed and sub-task stay. The
flip is consistent across cameras: the flipped left image plays the right camera's part, so a
flipped side sample gets the mirrored side correction. A walker bypassed on the left becomes one
bypassed on the right: the sub-task (confronting) is unchanged and the action mirrors with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from crowdpilot.config import require, require_positive
from crowdpilot.sim.car import CarConfig
from crowdpilot.sim.scene import CameraRig


@dataclass(frozen=True)
class AugmentConfig:
    """Switches and parameters of the augmentations (degrees, metres)."""

    side_cameras: bool = True
    flip: bool = True
    recovery_distance_m: float = 2.0
    flip_noise_deg: float = 1.0
    photometric: float = 0.0  # strength of the per-sample lighting change (0: off), see photometric()

    def __post_init__(self) -> None:
        require_positive(self, "augment", ("recovery_distance_m",))
        require(self.flip_noise_deg >= 0, "augment.flip_noise_deg", self.flip_noise_deg, "must not be negative")
        require(0.0 <= self.photometric < 1.0, "augment.photometric", self.photometric, "within 0..1 (1 excluded)")


def side_camera_correction_deg(rig: CameraRig, car: CarConfig, recovery_distance_m: float) -> float:
    """Steering (degrees) that returns the *left* camera's view to the centre line; the right
    camera's is its negative. Negative: the left view asks to steer right."""
    yaw = math.radians(rig.side_yaw_deg)
    # the centre line's point ahead, seen from a car displaced left by the offset and turned left by yaw
    vx, vy = recovery_distance_m, -rig.side_offset_m
    x = math.cos(yaw) * vx + math.sin(yaw) * vy
    y = -math.sin(yaw) * vx + math.cos(yaw) * vy
    kappa = 2.0 * y / (x * x + y * y)
    beta = math.asin(max(-0.99, min(0.99, kappa * car.wheelbase_m / 2)))
    steer = math.degrees(math.atan(2.0 * math.tan(beta)))
    return max(-car.max_steer_deg, min(car.max_steer_deg, steer))


def camera_steer_labels(steer_deg: np.ndarray, camera: str, correction_deg: float,
                        max_steer_deg: float = 50.0) -> np.ndarray:
    """Steering labels for frames of ``camera`` given the centre labels (degrees)."""
    offset = {"left": correction_deg, "center": 0.0, "right": -correction_deg}[camera]
    return np.clip(np.asarray(steer_deg, float) + offset, -max_steer_deg, max_steer_deg)


MIRROR_CAMERA = {"left": "right", "center": "center", "right": "left"}


def mirror(images: np.ndarray, steer_deg: np.ndarray, rng: np.random.Generator | None = None,
           noise_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Flip (N, H, W, 3) images left-right and negate their steering labels (+ noise if ``rng``)."""
    flipped = np.ascontiguousarray(images[:, :, ::-1])
    steer = -np.asarray(steer_deg, float)
    if rng is not None and noise_deg > 0:
        steer = steer + rng.normal(0.0, noise_deg, size=steer.shape)
    return flipped, steer


def photometric(images: np.ndarray, rng: np.random.Generator, strength: float) -> np.ndarray:
    """(N, H, W, 3) uint8 images, each with its own brightness, contrast and colour cast (see above).

    Per image and channel the change is affine, ``y = gain * x + offset`` around the image's mean,
    computed in torch (5x numpy's time on 2 cores: 19 s instead of 99 s for the demo's samples)."""
    n = len(images)
    contrast = torch.from_numpy(rng.uniform(1 - strength, 1 + strength, (n, 1, 1, 1)).astype(np.float32))
    brightness = torch.from_numpy(rng.uniform(1 - strength, 1 + strength, (n, 1, 1, 1)).astype(np.float32))
    cast = torch.from_numpy(rng.uniform(1 - strength / 3, 1 + strength / 3, (n, 1, 1, 3)).astype(np.float32))
    x = torch.from_numpy(np.ascontiguousarray(images)).float()
    mean = x.mean((1, 2, 3), keepdim=True)
    gain = contrast * brightness * cast
    out = torch.addcmul(mean * (1 - contrast) * brightness * cast, x, gain)
    return out.round_().clamp_(0, 255).to(torch.uint8).numpy()
