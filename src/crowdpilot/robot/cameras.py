"""The car's three cameras: side webcams through OpenCV, the centre RealSense through pyrealsense2.

Every frame is stamped with its capture time on one clock, ``time.monotonic`` (seconds; the clock
of the watchdog and of the bridge's reports), since three USB cameras share no hardware trigger:

- a webcam (:class:`OpenCvCapture`) through V4L2 with MJPG and a one-frame driver buffer
  (``CAP_PROP_BUFFERSIZE`` 1; the default four hand out frames ~100 ms old); its stamp is the V4L2
  buffer's own timestamp, which the kernel takes on ``CLOCK_MONOTONIC`` when the frame arrived,
  where that is within 0.5 s of now, else the host's clock when ``grab()`` returned (a video file);
- the RealSense (:class:`RealSenseCapture`): ``wait_for_frames().get_color_frame()``; a frame
  timestamp in the global or system time domain (ms on the host's wall clock) is moved onto the
  monotonic clock, a hardware-clock one is replaced by the arrival time.

Each camera runs a grab thread (:class:`GrabbedCamera`) that keeps only the newest frame, so the
drive loop never reads a stale buffer, converted to RGB and resized to the policy's size.
:class:`CarCameras` returns the three newest frames and their skew (the newest stamp minus the
oldest), which the drive loop records with every frame (``t_left_s``, ``t_center_s``,
``t_right_s``) and summarises per episode. The hardware libraries are optional: OpenCV
(``opencv-python-headless``) and ``pyrealsense2`` are imported when a camera is opened, with a
one-line error naming the package when one is missing.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from crowdpilot.errors import CrowdpilotError
from crowdpilot.labels import CAMERAS

PLAUSIBLE_S = 0.5  # a driver's timestamp further than this from now is on another clock


class CameraError(CrowdpilotError):
    """A camera cannot be opened, its library is missing, or it stopped giving frames (named)."""


def no_fresh_frame(name: str, wait_s: float) -> str:
    """The reason a tick's wait for a camera's fresh frame failed (the loop's and the watchdog's)."""
    return f"camera {name}: no fresh frame within {1000 * wait_s:.0f} ms of the tick"


class Capture(Protocol):
    """The small interface a camera backend meets: ``read()`` blocks for the next frame and returns
    (RGB uint8 image (H, W, 3), capture time on ``time.monotonic``), or raises CameraError."""

    name: str

    def read(self) -> tuple[np.ndarray, float]: ...
    def close(self) -> None: ...


@dataclass(frozen=True)
class CameraFrame:
    image: np.ndarray  # (height, width, 3) uint8 RGB, at the rig's size
    t_s: float  # capture time, time.monotonic seconds
    index: int  # 0 for the camera's first frame, then 1, 2, ...


@dataclass(frozen=True)
class RigFrames:
    """The newest frame of each camera at one read."""

    frames: dict[str, CameraFrame]

    @property
    def images(self) -> dict[str, np.ndarray]:
        return {name: f.image for name, f in self.frames.items()}

    @property
    def stamps(self) -> dict[str, float]:
        return {name: f.t_s for name, f in self.frames.items()}

    @property
    def skew_s(self) -> float:
        """The newest capture time minus the oldest (0 for one camera)."""
        t = list(self.stamps.values())
        return max(t) - min(t)

    @property
    def oldest_s(self) -> float:
        return min(self.stamps.values())


def _cv2():
    try:
        import cv2
    except ImportError:
        raise CameraError("the webcams need OpenCV: pip install opencv-python-headless "
                          "(or pip install 'crowdpilot[robot]')") from None
    return cv2


def resize(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """``image`` at width x height (OpenCV's area interpolation), unchanged when it is that size."""
    if image.shape[1] == width and image.shape[0] == height:
        return image
    return _cv2().resize(image, (width, height), interpolation=_cv2().INTER_AREA)


class OpenCvCapture:
    """A webcam through OpenCV: ``device`` a V4L2 device (``/dev/video2`` or its index ``2``), opened
    with V4L2, MJPG, ``width`` x ``height`` at ``fps`` and a one-frame buffer; anything else (a video
    file, a URL) opened as OpenCV's default backend opens it."""

    def __init__(self, device: str | int, width: int = 640, height: int = 480, fps: int = 30, name: str = ""):
        cv2 = self.cv2 = _cv2()
        self.name = name or str(device)
        dev = int(device) if isinstance(device, int) or str(device).isdigit() else str(device)
        self.is_device = isinstance(dev, int) or dev.startswith("/dev/video")
        self.cap = cv2.VideoCapture(dev, cv2.CAP_V4L2) if self.is_device else cv2.VideoCapture(dev)
        if not self.cap.isOpened():
            raise CameraError(f"camera {self.name}: OpenCV cannot open {device!r}"
                              + (" (is it plugged in, and the user in the video group?)" if self.is_device else ""))
        if self.is_device:
            # the fourcc first: a UVC camera offers its larger sizes and rates only in MJPG
            self.cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG"))
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
            self.cap.set(cv2.CAP_PROP_FPS, fps)
            self.cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)

    def read(self) -> tuple[np.ndarray, float]:
        if not self.cap.grab():
            raise CameraError(f"camera {self.name}: no frame from OpenCV (unplugged, or the end of the file)")
        now = time.monotonic()
        driver_s = self.cap.get(self.cv2.CAP_PROP_POS_MSEC) / 1000.0  # V4L2: the buffer's CLOCK_MONOTONIC stamp
        t_s = driver_s if self.is_device and abs(now - driver_s) < PLAUSIBLE_S else now
        ok, bgr = self.cap.retrieve()
        if not ok or bgr is None:
            raise CameraError(f"camera {self.name}: OpenCV grabbed a frame it cannot decode")
        return self.cv2.cvtColor(bgr, self.cv2.COLOR_BGR2RGB), t_s

    def close(self) -> None:
        self.cap.release()


def _realsense():
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise CameraError("the centre camera (a RealSense) needs pyrealsense2: pip install pyrealsense2 (x86-64 "
                          "and aarch64 wheels; on a Jetson see docs/robot.md)") from None
    return rs


class RealSenseCapture:
    """The RealSense's colour stream (``serial``: which one, "" for the first) at ``width`` x ``height``
    and ``fps``, in RGB."""

    def __init__(self, serial: str = "", width: int = 640, height: int = 480, fps: int = 30, name: str = "center",
                 timeout_ms: int = 1000):
        rs = self.rs = _realsense()
        self.name, self.timeout_ms = name, timeout_ms
        self.pipeline = rs.pipeline()
        config = rs.config()
        if serial:
            config.enable_device(serial)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        try:
            self.pipeline.start(config)
        except RuntimeError as exc:
            raise CameraError(f"camera {name}: the RealSense{' ' + serial if serial else ''} cannot start "
                              f"({exc})") from None

    def read(self) -> tuple[np.ndarray, float]:
        rs = self.rs
        try:
            frames = self.pipeline.wait_for_frames(self.timeout_ms)
        except RuntimeError as exc:
            raise CameraError(f"camera {self.name}: no frame from the RealSense ({exc})") from None
        now = time.monotonic()
        color = frames.get_color_frame()
        if not color:
            raise CameraError(f"camera {self.name}: the RealSense sent frames without colour")
        t_s = now
        if color.get_frame_timestamp_domain() in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
            wall_s = color.get_timestamp() / 1000.0  # ms on the host's wall clock: onto the monotonic one
            moved = now - (time.time() - wall_s)
            t_s = moved if abs(now - moved) < PLAUSIBLE_S else now
        return np.asanyarray(color.get_data()).copy(), t_s

    def close(self) -> None:
        try:
            self.pipeline.stop()
        except RuntimeError:
            pass


class GrabbedCamera:
    """A grab thread over ``capture`` keeping only its newest frame, resized to ``width`` x ``height``.
    A backend that fails stops the thread; :attr:`failure` says why (the watchdog trips on it)."""

    def __init__(self, capture: Capture, width: int, height: int):
        self.capture, self.width, self.height = capture, width, height
        self.name = capture.name
        self._newest: CameraFrame | None = None
        self._cv = threading.Condition()
        self._stop = threading.Event()
        self.failure: str | None = None
        self._thread = threading.Thread(target=self._run, name=f"crowdpilot-camera {self.name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        index = 0
        while not self._stop.is_set():
            try:
                image, t_s = self.capture.read()
                image = resize(np.ascontiguousarray(image[..., :3]), self.width, self.height)
            except Exception as exc:  # CameraError, or a backend's own: the camera is lost either way
                with self._cv:
                    self.failure = str(exc) if isinstance(exc, CameraError) else f"camera {self.name}: {exc}"
                    self._cv.notify_all()
                return
            with self._cv:
                self._newest = CameraFrame(image, t_s, index)
                self._cv.notify_all()
            index += 1

    @property
    def newest(self) -> CameraFrame | None:
        with self._cv:
            return self._newest

    def newest_s(self) -> float | None:
        frame = self.newest
        return None if frame is None else frame.t_s

    def wait_newer(self, index: int, timeout_s: float) -> CameraFrame | None:
        """The newest frame once it is newer than ``index`` (-1: any), or the newest there is after
        ``timeout_s``."""
        with self._cv:
            self._cv.wait_for(lambda: (self._newest is not None and self._newest.index > index)
                              or self.failure is not None, timeout_s)
            return self._newest

    def wait_fresh(self, after_s: float, deadline_s: float) -> CameraFrame | None:
        """The newest frame once one was captured at or after ``after_s`` (time.monotonic), or the
        newest there is at ``deadline_s`` (the caller checks its time)."""
        with self._cv:
            self._cv.wait_for(lambda: (self._newest is not None and self._newest.t_s >= after_s)
                              or self.failure is not None, max(0.0, deadline_s - time.monotonic()))
            return self._newest

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.capture.close()


class CarCameras:
    """The three cameras (``left``, ``center``, ``right``) as one rig; a context manager."""

    def __init__(self, cameras: Mapping[str, GrabbedCamera]):
        missing = [c for c in CAMERAS if c not in cameras]
        if missing:
            raise CameraError(f"the rig needs a {missing[0]} camera (it has {', '.join(cameras) or 'none'})")
        self.cameras = dict(cameras)
        self._last: dict[str, int] = {c: -1 for c in self.cameras}

    def read(self, timeout_s: float = 0.15, fresh_after_s: float | None = None,
             deadline_s: float | None = None) -> RigFrames:
        """The newest frame of each camera, each newer than at the previous read where one comes
        within ``timeout_s`` (the loop's 10 Hz gives a 30 fps camera three); CameraError naming the
        camera if one has failed or has given no frame at all by then.

        With ``fresh_after_s`` the centre camera's frame is its first captured at or after then
        (the drive loop's tick locked to it, so the frame is not up to a frame interval old), waited
        for until ``deadline_s``, past which it is a CameraError; the side cameras' newest follow."""
        end = time.monotonic() + timeout_s if deadline_s is None else deadline_s
        out = {}
        order = sorted(self.cameras, key=lambda n: n != "center") if fresh_after_s is not None else self.cameras
        for name in order:
            cam = self.cameras[name]
            if name == "center" and fresh_after_s is not None:
                frame = cam.wait_fresh(fresh_after_s, end)
                if cam.failure is None and (frame is None or frame.t_s < fresh_after_s):
                    raise CameraError(no_fresh_frame(name, end - fresh_after_s))
            else:
                frame = cam.wait_newer(self._last[name], max(0.0, end - time.monotonic()))
            if cam.failure is not None:
                raise CameraError(cam.failure)
            if frame is None:
                raise CameraError(cam.failure or f"camera {name}: no frame within {timeout_s:g} s of asking")
            out[name] = frame
            self._last[name] = frame.index
        return RigFrames({name: out[name] for name in self.cameras})

    def watch(self, watchdog, timeout_s: float = 0.15) -> None:
        """The watchdog trips when a camera fails or gives no fresh frame for ``timeout_s``."""
        from crowdpilot.robot.watchdog import Cause

        for name, cam in self.cameras.items():
            watchdog.add_check(lambda now, cam=cam: (Cause.CAMERA, cam.failure) if cam.failure else None)
            watchdog.watch_fresh(f"camera {name}", cam.newest_s, timeout_s)

    def close(self) -> None:
        for cam in self.cameras.values():
            cam.close()

    def __enter__(self) -> CarCameras:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def open_capture(name: str, source: str, width: int, height: int, fps: int) -> Capture:
    """A backend for a car config's camera entry: ``realsense`` or ``realsense:<serial>``, else a V4L2
    device (``/dev/video2``, ``2``) or a video file for OpenCV."""
    if source == "realsense" or source.startswith("realsense:"):
        return RealSenseCapture(source.partition(":")[2], width, height, fps, name=name)
    return OpenCvCapture(source, width, height, fps, name=name)


def open_cameras(sources: Mapping[str, str], capture_size: tuple[int, int], fps: int, size: tuple[int, int],
                 opener: Callable[[str, str, int, int, int], Capture] | None = None) -> CarCameras:
    """The rig of ``sources`` (camera name -> source string), captured at ``capture_size`` and ``fps``
    and handed out at ``size`` (width, height) by ``opener`` (:func:`open_capture`, looked up when
    called); every camera opened is closed again if one fails."""
    opener = opener or open_capture
    opened: dict[str, GrabbedCamera] = {}
    try:
        for name in CAMERAS:
            if name not in sources:
                raise CameraError(f"cameras.{name}: no source given")
            cap = opener(name, sources[name], *capture_size, fps)
            opened[name] = GrabbedCamera(cap, *size)
        return CarCameras(opened)
    except BaseException:
        for cam in opened.values():
            cam.close()
        raise
