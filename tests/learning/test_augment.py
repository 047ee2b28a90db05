import numpy as np
import pytest

from crowdpilot.learning.augment import MIRROR_CAMERA, camera_steer_labels, mirror, side_camera_correction_deg
from crowdpilot.sim.car import CarConfig
from crowdpilot.sim.scene import CameraRig


def test_side_camera_corrections_point_back_to_the_centre_line():
    corr = side_camera_correction_deg(CameraRig(), CarConfig(), 2.0)
    assert corr == pytest.approx(-10.18, abs=0.05)  # the left camera asks to steer right
    labels = {cam: camera_steer_labels(np.array([5.0]), cam, corr)[0] for cam in ("left", "center", "right")}
    assert labels["left"] < labels["center"] == 5.0 < labels["right"]
    assert labels["right"] - 5.0 == pytest.approx(5.0 - labels["left"])
    # a longer recovery is gentler; a camera turned further asks for more
    assert abs(side_camera_correction_deg(CameraRig(), CarConfig(), 4.0)) < abs(corr)
    assert abs(side_camera_correction_deg(CameraRig(side_yaw_deg=45), CarConfig(), 2.0)) > abs(corr)
    assert camera_steer_labels(np.array([48.0]), "right", corr)[0] == 50.0  # clipped to the range


def test_mirroring_twice_is_the_identity_and_swaps_the_side_cameras():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, size=(4, 6, 8, 3), dtype=np.uint8)
    steer = np.array([-20.0, 0.0, 3.5, 50.0])
    once_img, once_steer = mirror(images, steer)
    assert np.array_equal(once_img[:, :, 0], images[:, :, -1]) and once_steer.tolist() == [20.0, 0.0, -3.5, -50.0]
    twice_img, twice_steer = mirror(once_img, once_steer)
    assert np.array_equal(twice_img, images) and np.array_equal(twice_steer, steer)
    noisy = mirror(images, steer, rng, noise_deg=1.0)[1]
    assert np.abs(noisy + steer).max() < 5.0 and not np.array_equal(noisy, -steer)
    assert MIRROR_CAMERA["left"] == "right" and MIRROR_CAMERA[MIRROR_CAMERA["left"]] == "left"


def test_mirrored_left_view_looks_like_the_right_view():
    """On a symmetric straight street, the flipped left camera image resembles the right one."""
    from crowdpilot.sim.regions import Layout, RegionConfig
    from crowdpilot.sim.render import CameraRenderer
    from crowdpilot.sim.scenarios import Scenario, ScenarioConfig
    from crowdpilot.sim.world import World, WorldConfig

    region = RegionConfig("symmetric", "train", layout=Layout(max_curvature_per_m=0.0, tree_spacing_m=0.0,
                                                                 wall_fraction=0.0, path_width_m=(2.4, 2.4)))
    w = World(Scenario.PATH_FOLLOWING, region, 0, WorldConfig(scenario=ScenarioConfig(n_background=0)))
    r = CameraRenderer(CameraRig(width=64, height=48))
    r.load(w.campus, w.specs, w.crowd.positions)
    views = r.render(w.car, w.crowd.positions, w.crowd.velocities, 0.1)
    r.close()
    flipped_left = mirror(views["left"][None], np.zeros(1))[0][0].astype(int)
    same = np.abs(flipped_left - views["right"].astype(int)).mean()
    other = np.abs(views["left"].astype(int) - views["right"].astype(int)).mean()
    assert same < 0.5 * other


def test_photometric_changes_each_images_lighting_within_its_bounds():
    from crowdpilot.learning.augment import photometric

    rng = np.random.default_rng(0)
    images = np.full((400, 6, 8, 3), 100, np.uint8)
    images[:, :3] = 60  # some contrast to stretch
    out = photometric(images, np.random.default_rng(1), 0.3)
    assert out.dtype == np.uint8 and out.shape == images.shape
    ratio = out.reshape(400, -1, 3).mean(1) / images.reshape(400, -1, 3).mean(1)  # brightness x cast per channel
    assert ratio.min() > 0.7 * 0.9 - 0.01 and ratio.max() < 1.3 * 1.1 + 0.01
    assert ratio.std() > 0.1  # every image its own factors
    assert not np.allclose(ratio[:, 0], ratio[:, 1])  # a colour cast, not only brightness
    assert np.array_equal(out, photometric(images, np.random.default_rng(1), 0.3))  # seeded
    assert np.array_equal(photometric(images, rng, 0.0), images)
