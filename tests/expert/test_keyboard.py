"""The pygame keyboard/gamepad expert, driven by posted events under SDL's dummy video driver."""

import numpy as np
import pytest
from helpers import StraightLearner

pg = pytest.importorskip("pygame")

from crowdpilot.drive.loop import DriveConfig, drive_episode  # noqa: E402
from crowdpilot.errors import ExpertStopped  # noqa: E402
from crowdpilot.expert.contract import ExpertView, InterveningExpert  # noqa: E402
from crowdpilot.expert.keyboard import KeyboardConfig, KeyboardExpert  # noqa: E402
from crowdpilot.labels import Driver, SubTask  # noqa: E402
from crowdpilot.learning.backtrack import WEIGHTS  # noqa: E402
from crowdpilot.learning.methods import Backtracking  # noqa: E402
from crowdpilot.learning.rollouts import EpisodeRecorder  # noqa: E402
from crowdpilot.policy.model import PolicyOutput  # noqa: E402

COLOURS = {"left": (200, 0, 0), "center": (0, 200, 0), "right": (0, 0, 200)}


def _view(index=0, last=(0.0, 1.0), subtask=SubTask.CROSSING):
    obs = {c: np.full((24, 32, 3), rgb, np.uint8) for c, rgb in COLOURS.items()}
    obs["speed"] = np.array([1.0], np.float32)
    learner = PolicyOutput(subtask, 3.0, 0.8, (0.1, 0.1, 0.1, 0.7), (), ())
    return ExpertView(index, obs, learner, Driver.LEARNER, last)


def _key(key, down=True):
    pg.event.post(pg.event.Event(pg.KEYDOWN if down else pg.KEYUP, key=key, mod=0, unicode="", scancode=0))


@pytest.fixture
def device():
    with KeyboardExpert(KeyboardConfig(realtime=False, scale=2)) as d:
        pg.event.clear()
        yield d


def test_keys_take_over_steer_change_speed_and_name_a_sub_task(device):
    assert isinstance(device, InterveningExpert)
    said = device.poll(_view())
    assert not said.holding and said.action is None and said.subtask is None
    _key(pg.K_SPACE)
    _key(pg.K_LEFT)
    _key(pg.K_3)
    said = device.poll(_view(1, last=(4.0, 1.0)))
    # from where the car was, one step of the held arrow: 150 deg/s for 0.1 s
    assert said.holding and said.action == pytest.approx((19.0, 1.0))
    assert said.subtask is SubTask.PEDESTRIAN_FOLLOWING and "keyboard" in said.reason
    assert device.poll(_view(2)).action == pytest.approx((34.0, 1.0))  # still held
    _key(pg.K_LEFT, down=False)
    _key(pg.K_DOWN)
    said = device.poll(_view(3))
    assert said.action == pytest.approx((14.0, 0.85))  # returning to straight at 200 deg/s, slowing at 1.5 m/s^2
    for k in range(4, 20):
        said = device.poll(_view(k))
    assert said.action == pytest.approx((0.0, 0.0))  # straight, and stopped (never backwards)
    _key(pg.K_3, down=False)
    _key(pg.K_SPACE, down=False)
    said = device.poll(_view(20))
    assert not said.holding and said.action is None and said.subtask is None


def test_the_window_shows_the_three_cameras(device):
    device.poll(_view())
    screen = pg.display.get_surface()
    assert screen.get_size() == (640, 24 * 2 + 96)
    for k, rgb in enumerate(COLOURS.values()):
        assert tuple(screen.get_at((k * 64 + 32, 24)))[:3] == rgb
    # the text panel below them is drawn on (the meta-controller's choice, who drives, the naming)
    panel = pg.surfarray.array3d(screen)[:, 48:, :]
    assert (panel > 100).any()


def test_a_gamepad_takes_over_with_its_button_and_steers_with_its_sticks(device):
    pg.event.post(pg.event.Event(pg.JOYBUTTONDOWN, joy=0, instance_id=0, button=4))
    pg.event.post(pg.event.Event(pg.JOYBUTTONDOWN, joy=0, instance_id=0, button=3))
    pg.event.post(pg.event.Event(pg.JOYAXISMOTION, joy=0, instance_id=0, axis=3, value=0.5))
    pg.event.post(pg.event.Event(pg.JOYAXISMOTION, joy=0, instance_id=0, axis=1, value=-0.6))
    said = device.poll(_view())
    assert said.holding and said.action == pytest.approx((-25.0, 0.9)) and said.subtask is SubTask.CROSSING
    pg.event.post(pg.event.Event(pg.JOYAXISMOTION, joy=0, instance_id=0, axis=3, value=0.05))  # in the deadzone
    pg.event.post(pg.event.Event(pg.JOYAXISMOTION, joy=0, instance_id=0, axis=1, value=0.7))  # pulled back: stop
    assert device.poll(_view(1)).action == pytest.approx((0.0, 0.0))
    pg.event.post(pg.event.Event(pg.JOYBUTTONUP, joy=0, instance_id=0, button=4))
    assert not device.poll(_view(2)).holding


def test_escape_stops_the_session(device):
    _key(pg.K_ESCAPE)
    with pytest.raises(ExpertStopped, match="stopped the session"):
        device.poll(_view())


def test_the_device_drives_learn_from_intervention_in_the_simulator(straight_region, device):
    """Space and Left pressed at step 10 and Space let go at step 15 (posted just before the device
    reads them, as a person's keys would be): steps 5..9 relabelled from the action on the third
    held step, 10..14 recorded with the device's actions."""
    from crowdpilot.sim.env import CampusEnv
    from crowdpilot.sim.scenarios import ScenarioConfig
    from crowdpilot.sim.scene import CameraRig
    from crowdpilot.sim.world import WorldConfig

    presses = {10: [(pg.K_SPACE, True), (pg.K_LEFT, True)], 15: [(pg.K_SPACE, False), (pg.K_LEFT, False)]}
    inner, steps = StraightLearner(), []

    def learner(frame, subtask):  # the loop asks the learner just before it polls the device
        for key, down in presses.get(len(steps), []):
            _key(key, down)
        steps.append(subtask)
        return inner(frame, subtask)

    env = CampusEnv(scenario="path_following", region=straight_region, camera=CameraRig(width=32, height=24),
                    world=WorldConfig(scenario=ScenarioConfig(n_background=0), time_limit_s=3.0))
    rec = EpisodeRecorder(Backtracking(5, WEIGHTS["linear"], correction_ticks=device.correction_ticks))
    final = drive_episode(env, 0, device, learner, DriveConfig(takeover="return"), rec)
    env.close()
    frames = rec.frames
    assert final["interventions"] == 1 and final["takeover_reasons"] == ["keyboard: the person took over"]
    assert [i for i, f in enumerate(frames) if f.driver == int(Driver.EXPERT)] == list(range(10, 15))
    held = np.array([(frames[i].executed_steer_deg, frames[i].executed_speed_mps) for i in range(10, 15)])
    np.testing.assert_allclose(held, [(15.0, 1.0), (30.0, 1.0), (45.0, 1.0), (50.0, 1.0), (50.0, 1.0)], atol=1e-9)
    labelled = [i for i, f in enumerate(frames) if not np.isnan(f.target_steer_deg)]
    assert labelled == list(range(5, 15))
    for k in range(1, 6):
        assert frames[10 - k].target_steer_deg == pytest.approx((1 - k / 5) * 45.0)  # the third held step's 45 deg
    # handed back, the learner drove on (until a full-lock swerve's car left the path)
    assert len(frames) > 16 and all(f.driver == int(Driver.LEARNER) for f in frames[15:])


def test_crowdpilot_dagger_with_the_keyboard_expert_stops_cleanly_on_escape(tmp_path):
    """`crowdpilot dagger --expert keyboard` opens the window and drives the first episode; Escape
    (posted before the command starts) ends the session with a line saying where the data is."""
    from helpers import small_store
    from typer.testing import CliRunner

    from crowdpilot.cli import app
    from crowdpilot.learning.bc import new_policy
    from crowdpilot.policy.checkpoint import save_checkpoint
    from crowdpilot.policy.model import PolicyConfig

    store = small_store(tmp_path / "s")
    save_checkpoint(tmp_path / "bc.pt", new_policy(PolicyConfig(image_height=24, image_width=32, crop_top=4, hidden=8)))
    pg.display.init()
    pg.event.clear()
    _key(pg.K_ESCAPE)
    res = CliRunner().invoke(app, ["dagger", str(store.root), "--init", str(tmp_path / "bc.pt"), "--out",
                                   str(tmp_path / "run"), "--expert", "keyboard", "--pedestrians", "0"])
    assert res.exit_code == 0, res.output
    said = " ".join(res.output.split())  # the console wraps long lines (a long temporary path)
    assert "the person stopped the session" in said and "run the same command to go on" in said
    assert len(store.episode_ids()) == 2  # the demonstrations only: the stopped episode was not stored
    res = CliRunner().invoke(app, ["dagger", str(store.root), "--init", str(tmp_path / "bc.pt"), "--out",
                                   str(tmp_path / "run"), "--expert", "keyboard", "--method", "dagger"])
    assert res.exit_code != 0 and "a person does not give" in str(res.exception)
