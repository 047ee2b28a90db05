"""The cameras: synthetic backends with known timestamps and deterministic bytes through the grab
threads and the rig (newest frames, stamps, skew, resizing), an OpenCV capture of a generated
MJPG video, the RealSense path against a stand-in pyrealsense2, and a lost camera tripping the
watchdog into neutral on a pseudo-terminal."""

from __future__ import annotations

import sys
import time
import types

import numpy as np
import pytest
from robot_fakes import NEUTRAL_Q, PtyLine, SyntheticCapture, synthetic_image

from crowdpilot.robot.calibration import CarCalibration, ChannelCalibration
from crowdpilot.robot.cameras import (
    CameraError,
    CarCameras,
    GrabbedCamera,
    OpenCvCapture,
    RealSenseCapture,
    open_cameras,
)
from crowdpilot.robot.watchdog import Cause, Watchdog

cv2 = pytest.importorskip("cv2")  # the robot extra (in dev)

OFFSETS = {"left": 0.0, "center": 0.004, "right": 0.011}  # when each camera's frames come, after the left's
SEEDS = {"left": 1, "center": 2, "right": 3}


def synthetic_rig(start_s: float, frames: dict[str, int] | None = None, size=(32, 24)) -> CarCameras:
    return CarCameras({c: GrabbedCamera(SyntheticCapture(c, SEEDS[c], start_s, OFFSETS[c],
                                                         frames=(frames or {}).get(c)), *size) for c in OFFSETS})


def test_the_rig_gives_the_newest_frames_with_their_stamps_and_skew():
    start = time.monotonic() + 0.05
    with synthetic_rig(start) as rig:
        for k in (2, 5):  # read 5 ms after the right camera's frame k: all three have frame k, none k + 1
            time.sleep(max(0.0, start + OFFSETS["right"] + k / 30 + 0.005 - time.monotonic()))
            got = rig.read()
            for c, f in got.frames.items():
                assert f.index == k, (c, f.index)
                assert f.t_s == start + OFFSETS[c] + k / 30  # the backend's stamp, kept exactly
                assert f.image.tobytes() == synthetic_image(SEEDS[c], k, 32, 24).tobytes()
            assert got.skew_s == pytest.approx(0.011, abs=1e-9)
        # a read waits for frames newer than the last read's rather than handing out the same ones
        again = rig.read()
        assert all(f.index == 6 for f in again.frames.values())


def test_frames_are_resized_to_the_policys_size():
    start = time.monotonic()
    with synthetic_rig(start, size=(16, 12)) as rig:
        got = rig.read()
    want = cv2.resize(synthetic_image(SEEDS["center"], got.frames["center"].index, 32, 24), (16, 12),
                      interpolation=cv2.INTER_AREA)
    assert got.images["center"].shape == (12, 16, 3)
    assert got.images["center"].tobytes() == want.tobytes()


def test_a_lost_camera_is_named_and_trips_the_watchdog_into_neutral_on_the_line():
    from crowdpilot.robot.maestro import Maestro

    pytest.importorskip("serial")
    cal = CarCalibration(steering=ChannelCalibration(channel=0), throttle=ChannelCalibration(channel=1))
    line = PtyLine()
    maestro = Maestro.open(line.port, cal)
    start = time.monotonic()
    try:
        with synthetic_rig(start, frames={"right": 4}) as rig, Watchdog([maestro], say=lambda _: None) as dog:
            rig.watch(dog)
            while dog.tripped is None and time.monotonic() < start + 2:
                dog.command(10.0, 0.5)
                time.sleep(0.02)
        assert dog.tripped.cause is Cause.CAMERA and dog.tripped.reason == "camera right: unplugged"
        last_frame = start + OFFSETS["right"] + 3 / 30
        neutral = [t for t, ch, q in line.maestro_targets() if ch == 1 and q == NEUTRAL_Q]
        assert neutral and neutral[0] - last_frame <= 0.2
        with pytest.raises(CameraError, match="camera right: unplugged"):
            rig.read(timeout_s=0.05)
    finally:
        maestro.link.close()
        line.close()


def test_a_camera_that_fails_to_open_closes_the_others_and_says_which():
    opened: list[SyntheticCapture] = []

    def opener(name, source, w, h, fps):
        if name == "right":
            raise CameraError(f"camera right: OpenCV cannot open {source!r}")
        opened.append(SyntheticCapture(name, 0, time.monotonic()))
        return opened[-1]

    with pytest.raises(CameraError, match="camera right: OpenCV cannot open '/dev/video9'"):
        open_cameras({"left": "/dev/video2", "center": "realsense", "right": "/dev/video9"}, (640, 480), 30,
                     (32, 24), opener=opener)
    assert len(opened) == 2 and all(c.closed for c in opened)
    with pytest.raises(CameraError, match="needs a right camera"):
        CarCameras({"left": None, "center": None})


def test_opencv_reads_a_generated_mjpg_video_and_says_when_it_ends(tmp_path):
    path = tmp_path / "side.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    colours = [(40 * k % 256, 255 - 20 * k, 10 * k) for k in range(8)]  # RGB, one flat colour a frame
    for rgb in colours:
        writer.write(np.full((48, 64, 3), rgb[::-1], np.uint8))  # OpenCV writes BGR
    writer.release()
    t0 = time.monotonic()
    cap = OpenCvCapture(str(path), name="left")
    cam = GrabbedCamera(cap, 32, 24)
    seen = []
    while cam.failure is None and time.monotonic() < t0 + 2:
        frame = cam.wait_newer(seen[-1].index if seen else -1, 0.5)
        if frame is not None and (not seen or frame.index > seen[-1].index):
            seen.append(frame)
    cam.close()
    assert cam.failure == "camera left: no frame from OpenCV (unplugged, or the end of the file)"
    assert seen and seen[-1].index == len(colours) - 1
    for f in seen:  # MJPG is lossy: each frame's colour within a few levels, in RGB order
        assert f.image.shape == (24, 32, 3)
        assert np.abs(f.image.reshape(-1, 3).mean(0) - colours[f.index]).max() < 6
        assert t0 <= f.t_s <= time.monotonic()  # a file has no V4L2 stamp: the host's clock at grab
    with pytest.raises(CameraError, match="OpenCV cannot open"):
        OpenCvCapture(str(tmp_path / "none.avi"), name="left")


def fake_realsense(domain: str, stamp_ms: float):
    """A stand-in for pyrealsense2 with one colour frame stamped ``stamp_ms`` in ``domain``."""
    rs = types.ModuleType("pyrealsense2")
    rs.stream = types.SimpleNamespace(color="color")
    rs.format = types.SimpleNamespace(rgb8="rgb8")
    rs.timestamp_domain = types.SimpleNamespace(global_time="global", system_time="system", hardware_clock="hw")
    image = synthetic_image(7, 0, 32, 24)
    enabled = []

    class Color:
        def __bool__(self):
            return True

        def get_frame_timestamp_domain(self):
            return getattr(rs.timestamp_domain, domain)

        def get_timestamp(self):
            return stamp_ms

        def get_data(self):
            return image

    class Config:
        def enable_stream(self, *args):
            enabled.append(args)

        def enable_device(self, serial):
            enabled.append(("device", serial))

    class Pipeline:
        def start(self, config):
            pass

        def wait_for_frames(self, timeout_ms):
            return types.SimpleNamespace(get_color_frame=Color)

        def stop(self):
            pass

    rs.pipeline, rs.config = Pipeline, Config
    return rs, image, enabled


def test_the_realsense_frames_are_stamped_on_the_monotonic_clock(monkeypatch):
    lag_s = 0.03
    rs, image, enabled = fake_realsense("global_time", (time.time() - lag_s) * 1000)
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    cap = RealSenseCapture("123", 32, 24, 30)
    got, t_s = cap.read()
    now = time.monotonic()
    assert enabled == [("device", "123"), ("color", 32, 24, "rgb8", 30)]
    assert got.tobytes() == image.tobytes()
    assert now - lag_s - 0.01 <= t_s <= now - lag_s + 0.01  # the device's wall-clock stamp, moved
    rs, _, _ = fake_realsense("hardware_clock", 123.0)  # the camera's own clock: the arrival time instead
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    _, t_s = RealSenseCapture().read()
    assert abs(t_s - time.monotonic()) < 0.01


def test_without_pyrealsense2_the_error_is_one_line_naming_the_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import fails
    with pytest.raises(CameraError) as err:
        RealSenseCapture()
    assert "pip install pyrealsense2" in str(err.value) and "\n" not in str(err.value)
