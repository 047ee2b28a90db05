import os
import subprocess
import sys

import numpy as np

from crowdpilot.sim.regions import get_region
from crowdpilot.sim.render import CameraRenderer
from crowdpilot.sim.scenarios import Scenario
from crowdpilot.sim.scene import CameraRig
from crowdpilot.sim.world import World


def test_a_person_ahead_is_mid_centre_view_and_towards_the_car_axis_in_the_side_views():
    w = World(Scenario.PATH_FOLLOWING, get_region("train-1"), 0, standing=((3.0, 0.0),))
    empty = World(Scenario.PATH_FOLLOWING, get_region("train-1"), 0)
    r = CameraRenderer(CameraRig(width=96, height=72))
    r.load(w.campus, w.specs, w.crowd.positions)
    with_person = r.render(w.car, w.crowd.positions, w.crowd.velocities, 0.1)
    r.load(empty.campus, empty.specs, empty.crowd.positions)
    without = r.render(empty.car, empty.crowd.positions, empty.crowd.velocities, 0.1)
    diff = {k: np.abs(with_person[k].astype(int) - without[k].astype(int)).sum(-1) > 30 for k in with_person}
    cols = {k: np.flatnonzero(v.any(0)) for k, v in diff.items()}
    assert cols["center"].size > 3 and abs(cols["center"].mean() - 48) < 8  # straight ahead: mid image
    # the side cameras are turned outwards, so the same person sits towards their inner edge
    assert cols["left"].mean() > 0.7 * 96 and cols["right"].mean() < 0.3 * 96
    r.close()


def test_unusable_backend_is_one_clear_line():
    code = ("import os; os.environ['MUJOCO_GL']='nosuchgl'\n"
            "from crowdpilot.sim.render import select_gl_backend\n"
            "from crowdpilot.errors import RenderBackendError\n"
            "try:\n    select_gl_backend()\nexcept RenderBackendError as e:\n    print(e)\n")
    env = {k: v for k, v in os.environ.items() if k not in ("CROWDPILOT_GL_CHECKED", "MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert out.stdout.strip().startswith("MUJOCO_GL=nosuchgl cannot render offscreen here")
    assert len(out.stdout.strip().splitlines()) == 1


def test_torchvision_imports_after_rendering():
    """Mesa's LLVM loaded first used to crash Triton's import (a segmentation fault)."""
    code = ("from crowdpilot.sim.render import CameraRenderer\n"
            "from crowdpilot.sim.regions import get_region\n"
            "from crowdpilot.sim.scenarios import Scenario\n"
            "from crowdpilot.sim.world import World\n"
            "w = World(Scenario.PATH_FOLLOWING, get_region('train-1'), 0)\n"
            "r = CameraRenderer()\n"
            "r.load(w.campus, w.specs, w.crowd.positions)\n"
            "r.render(w.car, w.crowd.positions, w.crowd.velocities, 0.1)\n"
            "import torchvision\n"
            "print('fine')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "fine", out.stderr[-2000:]


def test_a_person_shows_a_face_in_front_and_hair_and_a_backpack_behind():
    """One frame tells an oncoming walker from one walking away (a symmetric body would not)."""
    from dataclasses import replace

    from crowdpilot.sim.regions import Randomization

    # the region's own look (its sun and colours, not an episode's draw): the shading the test reads
    region = replace(get_region("train-1"), randomize=Randomization())
    w = World(Scenario.PATH_FOLLOWING, region, 0, standing=((3.0, 0.0),))
    r = CameraRenderer(CameraRig(width=96, height=72))
    r.load(w.campus, w.specs, w.crowd.positions)
    person = int(np.argmin(np.hypot(*(w.crowd.positions - [w.car.x + 3.0, w.car.y]).T)))  # the one standing ahead
    views = {}
    for name, vx in (("front", -1.0), ("back", 1.0)):  # walking towards the car, or away from it
        vel = np.zeros_like(w.crowd.velocities)
        vel[person] = (vx * np.cos(w.car.yaw), vx * np.sin(w.car.yaw))
        views[name] = r.render(w.car, w.crowd.positions, vel, 0.1)["center"].astype(int)
    r.close()
    changed = np.abs(views["front"] - views["back"]).sum(-1) > 60
    assert changed.sum() > 30  # 76 pixels differ here; 4 did for the symmetric body
    spec = w.specs[person]
    backpack = np.array(spec.backpack_rgb) * 255
    # the backpack's colour (shaded) shows from behind only
    near = {k: (np.abs(v - backpack * 0.8).max(-1) < 45) & changed for k, v in views.items()}
    assert near["back"].sum() > near["front"].sum()


def test_the_centre_camera_alone_renders_the_same_view():
    """What evaluation renders: the policy drives from the centre camera alone."""
    import pytest

    w = World(Scenario.MIXED, get_region("train-2"), 1)
    views = []
    for cameras in (("left", "center", "right"), ("center",)):
        r = CameraRenderer(CameraRig(width=96, height=72), cameras=cameras)
        r.load(w.campus, w.specs, w.crowd.positions)
        views.append(r.render(w.car, w.crowd.positions, w.crowd.velocities, 0.1))
        r.close()
    assert set(views[1]) == {"center"} and views[1]["center"].shape == (72, 96, 3)
    # the same up to the rasteriser's rounding at another viewport offset (1 pixel of 6,912 off by 1 here)
    diff = np.abs(views[0]["center"].astype(int) - views[1]["center"].astype(int))
    assert diff.max() <= 2 and (diff > 0).any(-1).mean() < 1e-3
    with pytest.raises(ValueError, match="cameras=\\('middle',\\): distinct names among left, center, right"):
        CameraRenderer(cameras=("middle",))


def test_the_parts_render_labels_a_person_by_its_front_or_back_and_matches_the_image():
    """The pretraining labels: the walker's pixels are its parts, its face from the front, its
    backpack from behind; the sky is 0; and the labelled person is where the image shows one."""
    from crowdpilot.sim.scene import PARTS

    w = World(Scenario.PATH_FOLLOWING, get_region("train-1"), 0, standing=((3.0, 0.0),))
    empty = World(Scenario.PATH_FOLLOWING, get_region("train-1"), 0)
    r = CameraRenderer(CameraRig(width=96, height=72))
    r.load(w.campus, w.specs, w.crowd.positions)
    person = int(np.argmin(np.hypot(*(w.crowd.positions - [w.car.x + 3.0, w.car.y]).T)))
    parts, images = {}, {}
    for name, vx in (("front", -1.0), ("back", 1.0)):
        vel = np.zeros_like(w.crowd.velocities)
        vel[person] = (vx * np.cos(w.car.yaw), vx * np.sin(w.car.yaw))
        images[name] = r.render(w.car, w.crowd.positions, vel, 0.1)
        parts[name] = r.render_parts(w.car, w.crowd.positions)
    r.load(empty.campus, empty.specs, empty.crowd.positions)
    bare = r.render(empty.car, empty.crowd.positions, empty.crowd.velocities, 0.1)["center"].astype(int)
    r.close()
    idx = {p: PARTS.index(p) for p in PARTS}
    for name in ("front", "back"):
        assert set(parts[name]) == {"left", "center", "right"}
        c = parts[name]["center"]
        assert c.shape == (72, 96) and c.dtype == np.uint8 and c.max() < len(PARTS)
        assert (c[0] == idx["sky"]).mean() > 0.5 and (c[-1] == idx["path"]).mean() > 0.5  # sky on top, path below
    count = {n: np.bincount(parts[n]["center"].ravel(), minlength=len(PARTS)) for n in parts}
    assert count["front"][idx["skin"]] > count["back"][idx["skin"]]
    assert count["back"][idx["backpack"]] > 3 * count["front"][idx["backpack"]]  # 67 against 12 (its top edge)
    # the pixels labelled as the person are the pixels the person changes in the image
    person_px = parts["front"]["center"] >= idx["shirt"]
    changed = np.abs(images["front"]["center"].astype(int) - bare).sum(-1) > 30
    assert person_px.sum() > 30 and (person_px & changed).sum() > 0.8 * person_px.sum()
    assert (changed & ~person_px).sum() < 0.2 * changed.sum()
