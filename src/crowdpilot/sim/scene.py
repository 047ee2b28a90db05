"""The MuJoCo scene (MJCF) of a campus layout: ground, path, roadside objects, people, the car and
its three cameras.

Static objects of one material are merged into one mesh each, so the draw-call count (what costs
most in a software renderer) stays flat however many trees or walls a region has. People are
mocap bodies with hinged legs, posed by the renderer every frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from crowdpilot.config import require
from crowdpilot.labels import CAMERAS
from crowdpilot.sim.campus import Campus
from crowdpilot.sim.car import CarConfig
from crowdpilot.sim.crowd import PedestrianSpec
from crowdpilot.sim.textures import region_textures

# what a pixel shows, as :meth:`~crowdpilot.sim.render.CameraRenderer.render_parts` labels it: index 0
# is the sky (no geometry); a person's parts are told apart, so a face shows a walker's front and
# hair and a backpack its back. Every geom of the scene is named ``<part>`` or ``<body>:<part>``.
PARTS = ("sky", "grass", "path", "kerb", "tree", "post", "wall", "car",
         "shirt", "skin", "hair", "backpack", "trousers")
MESH_PARTS = {"path": "path", "kerb": "kerb", "trunk": "tree", "crown": "tree", "post": "post", "wall": "wall"}


def camera_subset(cameras) -> tuple[str, ...]:
    """``cameras`` as a tuple, checked to be distinct names among :data:`CAMERAS` (at least one)."""
    cameras = tuple(cameras)
    if not cameras or len(set(cameras)) != len(cameras) or any(c not in CAMERAS for c in cameras):
        raise ValueError(f"cameras={cameras!r}: distinct names among {', '.join(CAMERAS)}")
    return cameras


@dataclass(frozen=True)
class CameraRig:
    """Three cameras on the car, in the car frame (x forward, y left, z up; metres and degrees).

    The centre camera looks straight ahead; the left and right ones sit ``side_offset_m`` to either
    side and are turned ``side_yaw_deg`` outwards. The three-camera recovery labels of training use
    exactly these two numbers: a side camera sees the road as the centre camera would after a
    lateral shift of ``side_offset_m`` and a heading error of ``side_yaw_deg``.
    """

    width: int = 128
    height: int = 96
    fovy_deg: float = 60.0
    mount_height_m: float = 0.22
    forward_m: float = 0.20
    side_offset_m: float = 0.10
    side_yaw_deg: float = 30.0
    pitch_deg: float = 4.0

    def __post_init__(self) -> None:
        require(self.width > 0, "camera.width", self.width, "must be a positive number of pixels")
        require(self.height > 0, "camera.height", self.height, "must be a positive number of pixels")
        require(self.width <= 4096 and self.height <= 4096, "camera.size", (self.width, self.height),
                "at most 4096 pixels a side")
        require(10.0 <= self.fovy_deg <= 150.0, "camera.fovy_deg", self.fovy_deg, "within 10..150")
        require(0.0 <= self.side_yaw_deg <= 90.0, "camera.side_yaw_deg", self.side_yaw_deg, "within 0..90")
        require(self.mount_height_m > 0, "camera.mount_height_m", self.mount_height_m, "must be positive")

    def pose(self, name: str) -> tuple[tuple[float, float, float], float]:
        """Position (car frame, metres) and yaw (degrees, left positive) of camera ``name``."""
        side = {"left": 1.0, "center": 0.0, "right": -1.0}[name]
        return (self.forward_m, side * self.side_offset_m, self.mount_height_m), side * self.side_yaw_deg


class _Mesh:
    """Accumulates triangles of one material into a single MuJoCo mesh."""

    def __init__(self, textured: bool = False):
        self.textured = textured
        self.v: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.t: list[np.ndarray] = []
        self.n = 0

    def add(self, verts: np.ndarray, faces: np.ndarray, tex: np.ndarray | None = None) -> None:
        self.v.append(np.asarray(verts, dtype=float).reshape(-1, 3))
        self.f.append(np.asarray(faces, dtype=int).reshape(-1, 3) + self.n)
        if self.textured:
            self.t.append(np.asarray(tex, dtype=float).reshape(-1, 2))
        self.n += len(self.v[-1])

    def quad(self, a, b, c, d, tex=None) -> None:
        """Counter-clockwise quad a-b-c-d (seen from the side its normal points to)."""
        self.add(np.array([a, b, c, d]), np.array([[0, 1, 2], [0, 2, 3]]), tex)

    def ribbon(self, left: np.ndarray, right: np.ndarray, z: float, tex_v: np.ndarray | None = None) -> None:
        """A flat strip between two (K, 2) edge polylines, normal up; u runs 0 (left) to 1 (right)."""
        k = len(left)
        verts = np.zeros((2 * k, 3))
        verts[0::2, :2], verts[1::2, :2] = left, right
        verts[:, 2] = z
        i = 2 * np.arange(k - 1)
        faces = np.concatenate([np.stack([i, i + 1, i + 2], 1), np.stack([i + 1, i + 3, i + 2], 1)])
        tex = None
        if self.textured:
            tex = np.zeros((2 * k, 2))
            tex[1::2, 0] = 1.0
            tex[0::2, 1] = tex[1::2, 1] = tex_v
        self.add(verts, faces, tex)

    def prism(self, x: float, y: float, radius: float, z0: float, z1: float, sides: int = 6) -> None:
        a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
        ring = np.stack([x + radius * np.cos(a), y + radius * np.sin(a)], 1)
        for i in range(sides):
            p, q = ring[i], ring[(i + 1) % sides]
            self.quad((*p, z0), (*q, z0), (*q, z1), (*p, z1))
        top = np.concatenate([np.array([[x, y, z1]]), np.column_stack([ring, np.full(sides, z1)])])
        j = np.arange(sides)
        self.add(top, np.stack([np.zeros(sides, int), 1 + j, 1 + (j + 1) % sides], 1))

    def ellipsoid(self, c: tuple[float, float, float], rx: float, ry: float, rz: float,
                  slices: int = 8, stacks: int = 5) -> None:
        th = np.linspace(0, np.pi, stacks + 1)
        ph = np.linspace(0, 2 * np.pi, slices, endpoint=False)
        verts = [(c[0], c[1], c[2] + rz)]
        for t in th[1:-1]:
            for p in ph:
                verts.append((c[0] + rx * np.sin(t) * np.cos(p), c[1] + ry * np.sin(t) * np.sin(p),
                              c[2] + rz * np.cos(t)))
        verts.append((c[0], c[1], c[2] - rz))
        faces = []
        last = len(verts) - 1
        for j in range(slices):
            faces.append((0, 1 + j, 1 + (j + 1) % slices))
        for r in range(stacks - 2):
            for j in range(slices):
                a, b = 1 + r * slices + j, 1 + r * slices + (j + 1) % slices
                faces += [(a, a + slices, b), (b, a + slices, b + slices)]
        base = 1 + (stacks - 2) * slices
        for j in range(slices):
            faces.append((base + j, last, base + (j + 1) % slices))
        self.add(np.array(verts), np.array(faces))

    def box(self, cx: float, cy: float, yaw: float, hl: float, hd: float, h: float, tile_m=(4.0, 3.0)) -> None:
        """An upright box; textured faces tile every ``tile_m`` (along, up) metres."""
        c, s = math.cos(yaw), math.sin(yaw)

        def at(lx: float, ly: float, z: float):
            return (cx + c * lx - s * ly, cy + s * lx + c * ly, z)

        corners = [(-hl, -hd), (hl, -hd), (hl, hd), (-hl, hd)]
        for i in range(4):
            (ax, ay), (bx, by) = corners[i], corners[(i + 1) % 4]
            w = math.hypot(bx - ax, by - ay) / tile_m[0]
            tex = np.array([[0, h / tile_m[1]], [w, h / tile_m[1]], [w, 0], [0, 0]]) if self.textured else None
            self.quad(at(ax, ay, 0), at(bx, by, 0), at(bx, by, h), at(ax, ay, h), tex)
        tex = np.zeros((4, 2)) if self.textured else None
        self.quad(*(at(x, y, h) for x, y in corners), tex)

    def xml(self, name: str) -> str:
        v = np.concatenate(self.v)
        f = np.concatenate(self.f)
        attrs = f'name="{name}" vertex="{_fmt(v)}" face="{" ".join(map(str, f.ravel()))}"'
        if self.textured:
            attrs += f' texcoord="{_fmt(np.concatenate(self.t))}"'
        return f'<mesh {attrs} inertia="shell"/>'


def _fmt(a: np.ndarray) -> str:
    return " ".join(f"{x:.4g}" for x in np.asarray(a).ravel())


def _rgba(rgb, a: float = 1.0) -> str:
    return f"{rgb[0]:.3f} {rgb[1]:.3f} {rgb[2]:.3f} {a}"


def _static_meshes(campus: Campus) -> dict[str, _Mesh]:
    route = campus.route
    hw = route.half_width_m
    meshes = {k: _Mesh(textured=k in ("path", "wall")) for k in ("path", "kerb", "trunk", "crown", "post", "wall")}
    step = 5  # every 0.5 m
    idx = np.arange(0, len(route.s), step)
    if idx[-1] != len(route.s) - 1:
        idx = np.append(idx, len(route.s) - 1)
    centre, normal = route.xy[idx], route.normal[idx]
    left, right = centre + hw * normal, centre - hw * normal
    meshes["path"].ribbon(left, right, 0.006, (route.s[idx] - route.s[0]) / (2 * hw))
    kerb = campus.region.layout.kerb_height_m
    if kerb > 0:
        for side, edge in ((1.0, left), (-1.0, right)):
            outer = edge + side * 0.15 * normal
            inner_edge, outer_edge = (outer, edge) if side > 0 else (edge, outer)
            meshes["kerb"].ribbon(inner_edge, outer_edge, kerb)
            for i in range(len(edge) - 1):  # the kerb face towards the road
                a, b = edge[i], edge[i + 1]
                if side > 0:
                    meshes["kerb"].quad((*a, 0), (*b, 0), (*b, kerb), (*a, kerb))
                else:
                    meshes["kerb"].quad((*b, 0), (*a, 0), (*a, kerb), (*b, kerb))
    for sp in campus.side_paths:
        h = float(route.heading_at(sp.s_m))
        base = route.to_world(sp.s_m, sp.side * (hw - 0.05))
        out = np.array([-math.sin(h), math.cos(h)]) * sp.side
        along = np.array([math.cos(h), math.sin(h)])
        t = np.linspace(0, sp.length_m, 9)[:, None]
        mid = base + t * out
        l_edge, r_edge = mid - 0.5 * sp.width_m * along, mid + 0.5 * sp.width_m * along
        if sp.side < 0:
            l_edge, r_edge = r_edge, l_edge
        meshes["path"].ribbon(l_edge, r_edge, 0.004, t[:, 0] / sp.width_m)
    for o in campus.obstacles:
        if o.kind == "tree":
            trunk_h = 0.45 * o.height_m
            meshes["trunk"].prism(o.xy[0], o.xy[1], o.radius_m, 0.0, trunk_h + 0.3)
            r = 0.28 * o.height_m
            meshes["crown"].ellipsoid((o.xy[0], o.xy[1], trunk_h + 0.8 * r), r, r, 1.1 * r)
        else:
            meshes["post"].prism(o.xy[0], o.xy[1], o.radius_m, 0.0, o.height_m, sides=4)
    for w in campus.walls:
        meshes["wall"].box(w.xy[0], w.xy[1], w.yaw, w.half_length_m, w.half_depth_m, w.height_m)
    return {k: m for k, m in meshes.items() if m.n}


def _pedestrian_xml(i: int, p: PedestrianSpec, xy: np.ndarray) -> str:
    h = p.height_m
    hip, shoulder, head_r = 0.52 * h, 0.80 * h, 0.065 * h
    torso_rz = (shoulder - hip) / 2 + 0.04
    legs = "".join(
        f'<body name="p{i}_{side}" pos="0 {y:.3f} {hip:.3f}"><joint name="p{i}_{side}" type="hinge" axis="0 1 0"/>'
        f'<geom name="p{i}_{side}:trousers" type="capsule" fromto="0 0 0 0 0 {-(hip - 0.06):.3f}" '
        f'size="{0.055 * h / 1.7:.3f}" rgba="{_rgba(p.trousers_rgb)}"/></body>'
        for side, y in (("l", 0.085 * h / 1.7), ("r", -0.085 * h / 1.7)))
    return (
        f'<body name="p{i}" mocap="true" pos="{xy[0]:.3f} {xy[1]:.3f} 0">'
        f'<geom name="p{i}:shirt" type="ellipsoid" '
        f'size="{0.11 * h / 1.7:.3f} {0.8 * p.radius_m:.3f} {torso_rz:.3f}" '
        f'pos="0 0 {hip + torso_rz - 0.04:.3f}" rgba="{_rgba(p.shirt_rgb)}"/>'
        f'<geom name="p{i}:skin" type="sphere" size="{head_r:.3f}" pos="0 0 {h - head_r:.3f}" '
        f'rgba="{_rgba(p.skin_rgb)}"/>'
        # the body faces +x (its walking direction): hair and a backpack show its back, a face its front
        f'<geom name="p{i}:hair" type="sphere" size="{1.04 * head_r:.3f}" '
        f'pos="{-0.3 * head_r:.3f} 0 {h - 0.85 * head_r:.3f}" rgba="{_rgba(p.hair_rgb)}"/>'
        f'<geom name="p{i}:backpack" type="box" '
        f'size="{0.05 * h / 1.7:.3f} {0.6 * p.radius_m:.3f} {0.75 * torso_rz:.3f}" '
        f'pos="{-0.14 * h / 1.7:.3f} 0 {hip + 1.15 * torso_rz:.3f}" rgba="{_rgba(p.backpack_rgb)}"/>'
        f"{legs}</body>"
    )


def _camera_xml(rig: CameraRig, name: str) -> str:
    pos, yaw_deg = rig.pose(name)
    yaw, pitch = math.radians(yaw_deg), math.radians(rig.pitch_deg)
    fwd = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    up = np.cross(right, fwd)
    return (f'<camera name="{name}" pos="{pos[0]} {pos[1]} {pos[2]}" fovy="{rig.fovy_deg}" '
            f'xyaxes="{_fmt(right)} {_fmt(up)}"/>')


def build_scene(campus: Campus, specs: list[PedestrianSpec], ped_xy: np.ndarray, rig: CameraRig,
                car: CarConfig) -> tuple[str, dict[str, bytes]]:
    """MJCF text and its in-memory assets for one episode."""
    app, light = campus.region.appearance, campus.region.lighting
    meshes = _static_meshes(campus)
    lo, hi = campus.route.xy.min(0) - 30, campus.route.xy.max(0) + 30
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    az, el = math.radians(light.azimuth_deg), math.radians(light.elevation_deg)
    sun = -np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    colours = {"kerb": app.kerb_rgb, "trunk": app.trunk_rgb, "crown": app.crown_rgb, "post": app.post_rgb}
    geoms = []
    for name in meshes:
        look = f'material="{name}"' if name in ("path", "wall") else f'rgba="{_rgba(colours[name])}"'
        geoms.append(f'<geom name="{name}:{MESH_PARTS[name]}" type="mesh" mesh="{name}" {look}/>')
    d = light.diffuse
    xml = f"""<mujoco model="campus">
  <compiler angle="radian"/>
  <statistic extent="50" center="{centre[0]:.2f} {centre[1]:.2f} 0"/>
  <visual>
    <global offwidth="{3 * rig.width}" offheight="{rig.height}"/>
    <quality shadowsize="0" offsamples="0" numslices="8" numstacks="4" numquads="1"/>
    <map znear="0.002" zfar="3"/>
    <headlight ambient="{light.ambient} {light.ambient} {light.ambient}" diffuse="0.15 0.15 0.15" specular="0 0 0"/>
  </visual>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="{_fmt(app.sky_rgb)}"
             rgb2="{_fmt(app.horizon_rgb)}" width="64" height="64"/>
    <texture name="grass" type="2d" file="grass.png"/>
    <texture name="path" type="2d" file="path.png"/>
    <texture name="wall" type="2d" file="facade.png"/>
    <material name="grass" texture="grass" texuniform="true" texrepeat="0.25 0.25" specular="0" shininess="0"/>
    <material name="path" texture="path" specular="0.05" shininess="0.1"/>
    <material name="wall" texture="wall" specular="0" shininess="0"/>
    {"".join(m.xml(n) for n, m in meshes.items())}
  </asset>
  <worldbody>
    <light directional="true" castshadow="false" dir="{_fmt(sun)}" diffuse="{d} {d} {d}" specular="0 0 0"/>
    <geom name="grass" type="plane" size="{half[0]:.1f} {half[1]:.1f} 10" pos="{centre[0]:.2f} {centre[1]:.2f} 0"
          material="grass"/>
    {"".join(geoms)}
    <body name="car" mocap="true">
      <geom name="car" type="box" size="{car.half_length_m * 0.95:.3f} {car.half_width_m * 0.9:.3f} 0.045" pos="0 0 0.1"
            rgba="0.12 0.13 0.15 1"/>
      {"".join(_camera_xml(rig, n) for n in CAMERAS)}
    </body>
    {"".join(_pedestrian_xml(i, p, xy) for i, (p, xy) in enumerate(zip(specs, ped_xy, strict=True)))}
  </worldbody>
</mujoco>"""
    return xml, dict(region_textures(app))
