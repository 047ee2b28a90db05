"""Offscreen rendering of the three car cameras with MuJoCo.

The OpenGL backend is chosen once per process, before MuJoCo is imported: ``MUJOCO_GL`` if the user
set it, else EGL, else OSMesa, each probed in a short subprocess (a failed backend cannot be
swapped out inside a process once PyOpenGL has loaded). The choice is exported in the environment,
so worker processes inherit it without probing again.

All three cameras are drawn into one offscreen buffer side by side (one scene update, three
viewports, one pixel read), which is what keeps rendering near the cost of the draws themselves.
"""

from __future__ import annotations

import atexit
import importlib
import importlib.util
import math
import os
import subprocess
import sys
import weakref

import numpy as np

from crowdpilot.errors import RenderBackendError
from crowdpilot.sim.car import CarConfig
from crowdpilot.sim.geometry import range_and_bearing
from crowdpilot.sim.scene import CAMERAS, PARTS, CameraRig, build_scene, camera_subset

_PROBE = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"
_INSTALL = {"egl": "libegl1 and libgl1-mesa-dri", "osmesa": "libosmesa6"}


def _probe(backend: str) -> bool:
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        return subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, timeout=60).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def select_gl_backend() -> str:
    """Pick and export the OpenGL backend; raises RenderBackendError naming what to install."""
    chosen = os.environ.get("CROWDPILOT_GL_CHECKED")
    if chosen:
        return chosen
    requested = os.environ.get("MUJOCO_GL")
    if "mujoco" in sys.modules and requested:
        os.environ["CROWDPILOT_GL_CHECKED"] = requested
        return requested  # already imported: the process is committed to its backend
    candidates = [requested] if requested else ["egl", "osmesa"]
    for backend in candidates:
        if _probe(backend):
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            os.environ["CROWDPILOT_GL_CHECKED"] = backend
            return backend
    if requested:
        raise RenderBackendError(
            f"MUJOCO_GL={requested} cannot render offscreen here; unset it, or install "
            f"{_INSTALL.get(requested, 'its OpenGL library')}")
    raise RenderBackendError("no offscreen OpenGL backend works: install EGL (Debian: libegl1 libgl1-mesa-dri) "
                             "or OSMesa (Debian: libosmesa6), or render=False for state-only runs")


_LIVE: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_all() -> None:
    """Free GL contexts before interpreter teardown, when PyOpenGL can no longer do it cleanly."""
    for renderer in list(_LIVE):
        renderer.close()


def _load_triton_first() -> None:
    """Import Triton (shipped with CUDA builds of PyTorch) before Mesa's llvmpipe is loaded.

    Both carry an LLVM; when Mesa's is in the process first, importing Triton afterwards (as
    ``torch._dynamo`` does, e.g. on ``import torchvision``) crashes the interpreter with a
    segmentation fault. In the other order both work.
    """
    if "triton" not in sys.modules and importlib.util.find_spec("triton") is not None:
        importlib.import_module("triton")


class CameraRenderer:
    """Renders the car's cameras (all three, or the ``cameras`` named) for successive episodes;
    ``load`` a layout, then ``render``. A view is the same whichever others are drawn, up to the
    rasteriser's rounding (a level on a pixel or two)."""

    def __init__(self, rig: CameraRig = CameraRig(), car: CarConfig = CarConfig(),
                 cameras: tuple[str, ...] = CAMERAS):
        self.cameras = camera_subset(cameras)
        _load_triton_first()
        backend = select_gl_backend()
        import mujoco  # after the backend is fixed

        self._mj = mujoco
        self.rig = rig
        self.car = car
        n = len(self.cameras)
        # the backend's own context class, whatever mujoco picked when it was first imported
        gl_context = importlib.import_module(f"mujoco.{backend}").GLContext
        self._gl = gl_context(n * rig.width, rig.height)
        self._gl.make_current()
        self._con = None
        self._model = None
        self._buffer = np.empty((rig.height, n * rig.width, 3), dtype=np.uint8)
        _LIVE.add(self)

    def load(self, campus, specs, ped_xy: np.ndarray) -> None:
        """Build the MuJoCo scene of a new episode's layout and people."""
        mj = self._mj
        xml, assets = build_scene(campus, specs, ped_xy, self.rig, self.car)
        self._model = mj.MjModel.from_xml_string(xml, assets=assets)
        self._data = mj.MjData(self._model)
        self._gl.make_current()
        if self._con is not None:
            self._con.free()
        self._con = mj.MjrContext(self._model, mj.mjtFontScale.mjFONTSCALE_100)
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mj.MjvScene(self._model, maxgeom=self._model.ngeom + 16)
        self._opt = mj.MjvOption()
        self._pert = mj.MjvPerturb()
        self._cams = []
        for name in self.cameras:
            cam = mj.MjvCamera()
            cam.type = mj.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = self._model.camera(name).id
            self._cams.append(cam)
        n = len(specs)
        self._car_mocap = self._model.body("car").mocapid[0]
        self._ped_mocap = np.array([self._model.body(f"p{i}").mocapid[0] for i in range(n)], dtype=int)
        self._leg_qpos = np.array([[self._model.joint(f"p{i}_{s}").qposadr[0] for s in "lr"] for i in range(n)],
                                  dtype=int).reshape(-1, 2)
        root = self._model.body_rootid[self._model.geom_bodyid]
        ped_bodies = np.array([self._model.body(f"p{i}").id for i in range(n)], dtype=int)
        self._ped_geoms = [np.flatnonzero(root == b) for b in ped_bodies]
        owners = [np.full(len(g), i) for i, g in enumerate(self._ped_geoms)]
        self._geom_owner = np.concatenate(owners) if owners else np.zeros(0, int)
        self._ped_geom_ids = np.concatenate(self._ped_geoms) if n else np.zeros(0, int)
        self._ped_alpha = self._model.geom_rgba[self._ped_geom_ids, 3].copy()
        half_hfov = math.atan(math.tan(math.radians(self.rig.fovy_deg) / 2) * self.rig.width / self.rig.height)
        self._cull_half_angle = half_hfov
        self._cam_poses = [self.rig.pose(name) for name in self.cameras]
        self._yaw = np.zeros(n)
        self._phase = np.zeros(n)
        k = len(self.cameras)
        self._rects = [mj.MjrRect(i * self.rig.width, 0, self.rig.width, self.rig.height) for i in range(k)]
        self._full = mj.MjrRect(0, 0, k * self.rig.width, self.rig.height)
        # each geom's index in PARTS, from its name (``<part>`` or ``<body>:<part>``, see sim.scene)
        names = [self._model.geom(g).name for g in range(self._model.ngeom)]
        self._geom_part = np.array([PARTS.index(n.rsplit(":", 1)[-1]) for n in names], dtype=np.uint8)

    def _pose(self, car, ped_xy: np.ndarray, ped_velocity: np.ndarray, dt_s: float) -> None:
        d = self._data
        d.mocap_pos[self._car_mocap] = (car.x, car.y, 0.0)
        d.mocap_quat[self._car_mocap] = (math.cos(car.yaw / 2), 0.0, 0.0, math.sin(car.yaw / 2))
        if len(ped_xy):
            speed = np.hypot(ped_velocity[:, 0], ped_velocity[:, 1])
            moving = speed > 0.05
            self._yaw = np.where(moving, np.arctan2(ped_velocity[:, 1], ped_velocity[:, 0]), self._yaw)
            self._phase = (self._phase + speed * dt_s / 0.65 * np.pi) % (2 * np.pi)  # a stride of 1.3 m
            d.mocap_pos[self._ped_mocap, :2] = ped_xy
            half = self._yaw / 2
            d.mocap_quat[self._ped_mocap] = np.stack([np.cos(half), 0 * half, 0 * half, np.sin(half)], 1)
            swing = 0.45 * np.minimum(speed / 0.8, 1.0) * np.sin(self._phase)
            d.qpos[self._leg_qpos[:, 0]] = swing
            d.qpos[self._leg_qpos[:, 1]] = -swing
        self._mj.mj_kinematics(self._model, d)
        self._mj.mj_camlight(self._model, d)

    def _cull(self, car, ped_xy: np.ndarray, pose) -> None:
        """Hide the people outside this camera's horizontal field of view (they cost draws, not pixels)."""
        if not len(ped_xy):
            return
        (fx, fy, _), yaw_deg = pose
        c, s = math.cos(car.yaw), math.sin(car.yaw)
        cx, cy = car.x + c * fx - s * fy, car.y + s * fx + c * fy
        dist, bearing = range_and_bearing(ped_xy, cx, cy, car.yaw + math.radians(yaw_deg))
        margin = np.arcsin(np.minimum(1.0, 0.6 / np.maximum(dist, 1e-6)))
        visible = (dist < 1.0) | ((bearing < self._cull_half_angle + margin) & (dist < 60.0))
        self._model.geom_rgba[self._ped_geom_ids, 3] = np.where(visible[self._geom_owner], self._ped_alpha, 0.0)

    def render(self, car, ped_xy: np.ndarray, ped_velocity: np.ndarray, dt_s: float) -> dict[str, np.ndarray]:
        """The views as ``{camera name: uint8 (H, W, 3)}`` arrays, top row first."""
        mj = self._mj
        self._pose(car, ped_xy, ped_velocity, dt_s)
        self._gl.make_current()
        for rect, cam, pose in zip(self._rects, self._cams, self._cam_poses, strict=True):
            self._cull(car, ped_xy, pose)
            mj.mjv_updateScene(self._model, self._data, self._opt, self._pert, cam, mj.mjtCatBit.mjCAT_ALL,
                               self._scene)
            mj.mjr_render(rect, self._scene, self._con)
        mj.mjr_readPixels(self._buffer, None, self._full, self._con)
        frame = self._buffer[::-1]
        w = self.rig.width
        return {name: np.ascontiguousarray(frame[:, i * w:(i + 1) * w]) for i, name in enumerate(self.cameras)}

    def render_parts(self, car, ped_xy: np.ndarray) -> dict[str, np.ndarray]:
        """What every pixel of the views shows, as ``{camera name: uint8 (H, W)}`` indices into
        :data:`~crowdpilot.sim.scene.PARTS` (0 where no geometry: the sky), for the pose of the last
        :meth:`render` (MuJoCo's segmentation rendering: flat colours that encode each drawn geom)."""
        mj, scene = self._mj, self._scene
        flags = (mj.mjtRndFlag.mjRND_SEGMENT, mj.mjtRndFlag.mjRND_IDCOLOR)
        self._gl.make_current()
        for f in flags:
            scene.flags[f] = 1
        luts = []
        try:
            for rect, cam, pose in zip(self._rects, self._cams, self._cam_poses, strict=True):
                self._cull(car, ped_xy, pose)
                mj.mjv_updateScene(self._model, self._data, self._opt, self._pert, cam, mj.mjtCatBit.mjCAT_ALL,
                                   scene)
                # a pixel holds (segid + 1) in its 24 bits; segid indexes this scene's geoms
                lut = np.zeros(scene.ngeom + 2, dtype=np.uint8)
                for i in range(scene.ngeom):
                    g = scene.geoms[i]
                    if g.segid >= 0 and g.objtype == mj.mjtObj.mjOBJ_GEOM:
                        lut[g.segid + 1] = self._geom_part[g.objid]
                luts.append(lut)
                mj.mjr_render(rect, scene, self._con)
            mj.mjr_readPixels(self._buffer, None, self._full, self._con)
        finally:
            for f in flags:
                scene.flags[f] = 0
        px = self._buffer[::-1].astype(np.int64)
        ids = px[..., 0] | (px[..., 1] << 8) | (px[..., 2] << 16)
        w = self.rig.width
        return {name: lut[np.minimum(ids[:, i * w:(i + 1) * w], len(lut) - 1)]
                for i, (name, lut) in enumerate(zip(self.cameras, luts, strict=True))}

    def close(self) -> None:
        if self._con is not None:
            self._con.free()
            self._con = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
