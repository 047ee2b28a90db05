import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from crowdpilot.errors import ActionError, ConfigError, UnknownNameError
from crowdpilot.labels import SubTask
from crowdpilot.sim.env import ENV_ID, CampusEnv
from crowdpilot.sim.scene import CameraRig


def _check_env_strictly(env, **kwargs) -> None:
    """gymnasium's ``check_env`` with every warning an error (none muted)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, **kwargs)


@pytest.mark.parametrize("cameras", [False, True])
def test_check_env_passes_with_no_warning(cameras):
    env = gym.make(ENV_ID, scenario="crossing", region="test-1", render_cameras=cameras).unwrapped
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)  # what gym.make gives: normalised
    _check_env_strictly(env, skip_render_check=False)
    env.close()


def test_the_env_is_found_after_import_crowdpilot_and_by_the_module_form():
    code = ("import gymnasium as gym, crowdpilot; env = gym.make('crowdpilot/Campus-v0', render_cameras=False); "
            "env2 = gym.make('crowdpilot:crowdpilot/Campus-v0', render_cameras=False); "
            "print(env.unwrapped.actions, env2.unwrapped.actions)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split() == ["normalized", "normalized"]


def test_normalised_actions_map_onto_the_physical_ones():
    phys = CampusEnv(scenario="path_following", region="test-1", render_cameras=False)
    norm = CampusEnv(scenario="path_following", region="test-1", render_cameras=False, actions="normalized")
    phys.reset(seed=4)
    norm.reset(seed=4)
    for k in range(20):
        steer, speed = 0.3 * np.sin(k / 4), 0.2 + 0.03 * k
        phys.step([steer * 50.0, (speed + 1) / 2 * 1.5])
        norm.step([steer, speed])
        assert (phys.world.car.x, phys.world.car.y) == (norm.world.car.x, norm.world.car.y)
    with pytest.raises(ActionError, match="within -1..1"):
        norm.step([0.0, 1.5])
    with pytest.raises(ConfigError, match="actions='degrees'"):
        CampusEnv(actions="degrees")


def test_observation_is_three_images_and_speed():
    env = CampusEnv(scenario="confronting", region="train-2", camera=CameraRig(width=64, height=48))
    obs, info = env.reset(seed=0)
    assert set(obs) == {"left", "center", "right", "speed"}
    for name in ("left", "center", "right"):
        assert obs[name].shape == (48, 64, 3) and obs[name].dtype == np.uint8
        assert obs[name].std() > 5  # a picture, not a blank
    assert not np.array_equal(obs["left"], obs["right"])
    assert obs["speed"].shape == (1,) and obs["speed"][0] == 0.0
    assert info["subtask"] in SubTask and info["outcome"] is None and "state" in info
    env.close()


def test_centre_camera_only_env_observes_and_checks_as_a_gymnasium_env():
    env = CampusEnv(scenario="crossing", region="test-1", camera=CameraRig(width=64, height=48), cameras=("center",),
                    actions="normalized")
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"center", "speed"} and set(env.observation_space.spaces) == {"center", "speed"}
    _check_env_strictly(env, skip_render_check=True)
    env.close()
    with pytest.raises(ValueError, match="cameras=\\(\\): distinct names"):
        CampusEnv(cameras=())


def test_same_seed_gives_byte_identical_frames_and_metrics():
    def run():
        env = CampusEnv(scenario="mixed", region="test-3", camera=CameraRig(width=64, height=48))
        obs, _ = env.reset(seed=11)
        frames = [obs["center"].tobytes()]
        for k in range(25):
            obs, _, term, trunc, info = env.step([10.0 * np.sin(k / 5), 0.9])
            frames.append(b"".join(obs[n].tobytes() for n in ("left", "center", "right")))
        env.close()
        return frames, info["state"]

    (f1, s1), (f2, s2) = run(), run()
    assert f1 == f2
    assert s1 == s2


def test_state_only_episode_ends_with_metrics_and_terminates_on_collision():
    env = CampusEnv(scenario="pedestrian_following", region="train-1", render_cameras=False)
    obs, _ = env.reset(seed=5)
    assert set(obs) == {"speed"}
    while True:
        obs, reward, term, trunc, info = env.step([0.0, 1.5])  # full speed into the leader
        if term or trunc:
            break
    assert term and not trunc
    assert info["outcome"] in ("collision", "violation")
    m = info["metrics"]
    assert m["outcome"] == info["outcome"] and m["min_surface_distance_m"] < 0.3
    assert m["time_s"] == pytest.approx(info["state"].t_s)


@pytest.mark.parametrize("action, message", [
    ([float("nan"), 1.0], "steering_deg=nan"),
    ([0.0, float("inf")], "speed_mps=inf"),
    ([60.0, 1.0], "steering_deg=60: outside -50..50"),
    ([0.0, -0.5], "speed_mps=-0.5: outside 0..1.5"),
    ([0.0, 1.0, 2.0], "shape \\(2,\\)"),
])
def test_bad_actions_are_refused_with_the_value(action, message):
    env = CampusEnv(scenario="path_following", region="train-1", render_cameras=False)
    env.reset(seed=0)
    with pytest.raises(ActionError, match=message):
        env.step(action)


def test_unknown_names_and_bad_sizes_are_refused():
    with pytest.raises(UnknownNameError, match="unknown scenario 'crossng'"):
        CampusEnv(scenario="crossng")
    with pytest.raises(UnknownNameError, match="unknown region 'test-9'"):
        CampusEnv(region="test-9")
    with pytest.raises(ConfigError, match="camera.height=-4"):
        CameraRig(height=-4)
    with pytest.raises(ConfigError, match="camera.width=0"):
        CameraRig(width=0)


def test_reset_options_pick_scenario_and_region():
    env = CampusEnv(scenario="path_following", region="train", render_cameras=False)
    _, info = env.reset(seed=1, options={"scenario": "crossing", "region": "test-4"})
    assert info["scenario"] == "crossing" and info["region"] == "test-4"
    _, info = env.reset(seed=1)
    assert info["scenario"] == "path_following" and info["region"].startswith("train-")
