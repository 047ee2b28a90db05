"""``crowdpilot car calibrate``: the walk-through with scripted answers, reading the receiver's
pulses through a bridge on a pseudo-terminal or taking typed ones, and writing a car config that
loads; bad answers are asked again with a one-line reason."""

from __future__ import annotations

import io
import time

import pytest
from robot_fakes import FakeBoard

from crowdpilot.robot.bridge import Bridge
from crowdpilot.robot.calibrate import CalibrationStopped, calibrate
from crowdpilot.robot.calibration import CarCalibration
from crowdpilot.robot.config import load_robot_config

serial = pytest.importorskip("serial")


class ScriptedStdin:
    """The user: before each answer, the transmitter's sticks are put where the prompt asked."""

    def __init__(self, board: FakeBoard, steps: list[tuple[tuple[int, int] | None, str]]):
        self.board, self.steps = board, list(steps)

    def readline(self) -> str:
        if not self.steps:
            return ""
        sticks, text = self.steps.pop(0)
        if sticks is not None:
            self.board.rc = (*sticks, 1900)
            time.sleep(0.03)  # a report at the new pulses before the bridge is read
        return text + "\n"


def test_with_the_bridge_the_pulses_are_read_off_the_receiver(tmp_path):
    board = FakeBoard()
    bridge = Bridge.open(board.port, CarCalibration(), check_limits=False)
    try:
        stdin = ScriptedStdin(board, [((1512, 1500), ""), ((1100, 1500), ""), ((1904, 1500), ""),  # reversed
                                      ((1500, 1496), ""), ((1500, 2000), ""), ((1500, 1004), ""),
                                      (None, "1700")])
        out = io.StringIO()
        robot = calibrate(tmp_path / "car.toml", stdin, out, bridge, bridge_port=board.port, sample_s=0.06)
    finally:
        bridge.close()
        board.close()
    cal = robot.calibration
    s, t = cal.steering, cal.throttle
    assert (s.min_us, s.neutral_us, s.max_us, s.reversed) == (1100, 1512, 1904, True)  # left lowers the pulse
    assert (t.min_us, t.neutral_us, t.max_us, t.reversed) == (1004, 1496, 2000, False)
    assert (s.channel, t.channel, cal.cap_us) == (0, 1, 1700)
    assert (robot.actuator.driver, robot.actuator.port) == ("bridge", board.port)
    assert "kCarLimits = {1100, 1512, 1904, 1004, 1496, 2000, 1700, false}" in out.getvalue()


def test_typed_pulses_are_checked_and_asked_again_and_an_existing_config_gives_the_defaults(tmp_path):
    # steering: neutral 1500, left 2000 (after 'abc'), right 1000, channel 3000 -> refused, '' -> 0
    answers = ["1500", "abc", "2000", "1000", "30", "", "1500", "1900", "1100", "", "1750"]
    out = io.StringIO()
    calibrate(tmp_path / "car.toml", io.StringIO("\n".join(answers) + "\n"), out, maestro_port="/dev/ttyACM1")
    text = out.getvalue()
    assert "'abc' is not a number; try again" in text and "a channel 0..23; try again" in text
    robot = load_robot_config(tmp_path / "car.toml")
    s, t = robot.calibration.steering, robot.calibration.throttle
    assert (s.min_us, s.neutral_us, s.max_us, s.reversed, s.channel) == (1000, 1500, 2000, False, 0)
    assert (t.min_us, t.neutral_us, t.max_us, t.channel, robot.calibration.cap_us) == (1100, 1500, 1900, 1, 1750)
    assert (robot.actuator.driver, robot.actuator.port) == ("maestro", "/dev/ttyACM1")
    # again, Enter everywhere: the file's values are kept; a cap past full forward is refused
    out = io.StringIO()
    calibrate(tmp_path / "car.toml", io.StringIO("\n" * 8 + "1950\n\n"), out)
    assert "1950 us is not between neutral and full forward (1500..1900 us); try again" in out.getvalue()
    assert load_robot_config(tmp_path / "car.toml") == robot


def test_input_that_ends_early_writes_nothing(tmp_path):
    with pytest.raises(CalibrationStopped, match="the input ended before the walk-through"):
        calibrate(tmp_path / "car.toml", io.StringIO("1500\n"), io.StringIO())
    assert not (tmp_path / "car.toml").exists()


def test_the_command_walks_through_on_the_terminal(tmp_path):
    from typer.testing import CliRunner

    from crowdpilot.cli import app

    answers = "\n".join(["1500", "2000", "1000", "0", "1500", "2000", "1000", "1", "1750"]) + "\n"
    result = CliRunner().invoke(app, ["car", "calibrate", "--out", str(tmp_path / "car.toml"), "--maestro", "/dev/m"],
                                input=answers)
    assert result.exit_code == 0, result.output
    assert f"car config written to {tmp_path / 'car.toml'}" in result.output
    assert load_robot_config(tmp_path / "car.toml").actuator.port == "/dev/m"
