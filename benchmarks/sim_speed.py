"""Simulator speed: env steps per second with and without rendering, against a bare MuJoCo render.

Pins itself to one core (the issue's measure), runs the expert in a mixed route with 20 background
pedestrians, and times ``env.step`` only (the expert's own cost is printed apart). The "bare"
figure is MuJoCo's stock ``mujoco.Renderer`` drawing the same scene from the same three cameras
with nothing else going on, so ``step / bare`` is the overhead of everything that is ours.
Figures are medians over chunks of steps; the machine is shared, so quote ratios.

    python benchmarks/sim_speed.py [--steps 600] [--cores 1]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np


def _chunks(fn, n_chunks: int, per_chunk: int) -> float:
    """Median seconds per call of ``fn`` over ``n_chunks`` chunks of ``per_chunk`` calls."""
    times = []
    for _ in range(n_chunks):
        t = time.perf_counter()
        for _ in range(per_chunk):
            fn()
        times.append((time.perf_counter() - t) / per_chunk)
    return statistics.median(times)


def _env(render: bool, pedestrians: int, width: int, height: int):
    from crowdpilot.expert import ScriptedExpert
    from crowdpilot.sim.env import CampusEnv
    from crowdpilot.sim.scenarios import ScenarioConfig
    from crowdpilot.sim.scene import CameraRig
    from crowdpilot.sim.world import WorldConfig

    world = WorldConfig(scenario=ScenarioConfig(n_background=pedestrians))
    env = CampusEnv(scenario="mixed", region="train", render_cameras=render, camera=CameraRig(width, height),
                    world=world)
    return env, ScriptedExpert.of(world)


def bench_env(render: bool, steps: int, pedestrians: int, width: int, height: int) -> dict:
    """The expert drives; ``env.step``, ``expert.act`` and the takeover gate's check of the
    executed action (what a learner's every step costs in collection and evaluation) are timed
    apart, step by step."""
    from crowdpilot.expert import ScriptedExpert

    env, expert = _env(render, pedestrians, width, height)
    gate = ScriptedExpert(expert.cfg, expert.car, expert.rules)
    step_times, act_times, gate_times = [], [], []
    seed = 0
    _, info = env.reset(seed=seed)
    while len(step_times) < steps:
        t0 = time.perf_counter()
        action = expert.act(info["state"])
        t1 = time.perf_counter()
        gate.takeover(info["state"], action, action)
        gate_times.append(time.perf_counter() - t1)
        t1 = time.perf_counter()
        _, _, term, trunc, info = env.step(action)
        t2 = time.perf_counter()
        act_times.append(t1 - t0)
        step_times.append(t2 - t1)
        if term or trunc:
            seed += 1
            expert.reset()
            gate.reset()
            _, info = env.reset(seed=seed)
    env.close()
    step_times = step_times[20:]
    chunk = max(1, len(step_times) // 10)
    means = [statistics.fmean(step_times[i:i + chunk]) for i in range(0, len(step_times) - chunk + 1, chunk)]
    return {"step_s": statistics.median(means), "act_s": statistics.median(act_times),
            "gate_s": statistics.median(gate_times)}


def bench_state_replay(episodes: int, pedestrians: int) -> float:
    """``env.step`` alone, state only: record the expert's actions, then replay whole episodes."""
    env, expert = _env(False, pedestrians, 128, 96)
    recorded = []
    for seed in range(episodes):
        expert.reset()
        _, info = env.reset(seed=seed)
        actions = []
        while True:
            actions.append(expert.act(info["state"]))
            _, _, term, trunc, info = env.step(actions[-1])
            if term or trunc:
                break
        recorded.append((seed, actions))
    rates = []
    for _ in range(3):
        for seed, actions in recorded:
            env.reset(seed=seed)
            t = time.perf_counter()
            for a in actions:
                env.step(a)
            rates.append((time.perf_counter() - t) / len(actions))
    return statistics.median(rates)


def bench_bare_render(pedestrians: int, width: int, height: int) -> dict:
    """Stock mujoco.Renderer on the same scene and cameras; and our three-viewport renderer alone."""
    from crowdpilot.sim.regions import get_region
    from crowdpilot.sim.render import CameraRenderer, select_gl_backend
    from crowdpilot.sim.scenarios import Scenario, ScenarioConfig
    from crowdpilot.sim.scene import CAMERAS, CameraRig, build_scene
    from crowdpilot.sim.world import World, WorldConfig

    backend = select_gl_backend()
    import mujoco

    w = World(Scenario.MIXED, get_region("train-1"), 0, WorldConfig(scenario=ScenarioConfig(n_background=pedestrians)))
    rig = CameraRig(width, height)
    ours = CameraRenderer(rig)
    ours.load(w.campus, w.specs, w.crowd.positions)
    for _ in range(10):
        ours.render(w.car, w.crowd.positions, w.crowd.velocities, 0.1)
    ours_s = _chunks(lambda: ours.render(w.car, w.crowd.positions, w.crowd.velocities, 0.1), 7, 30)
    ours.close()

    xml, assets = build_scene(w.campus, w.specs, w.crowd.positions, rig, w.cfg.car)
    model = mujoco.MjModel.from_xml_string(xml, assets=assets)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    renderer = mujoco.Renderer(model, height, width)

    def bare():
        for cam in CAMERAS:
            renderer.update_scene(data, camera=cam)
            renderer.render()

    for _ in range(10):
        bare()
    bare_s = _chunks(bare, 7, 30)
    renderer.close()
    return {"bare_s": bare_s, "ours_render_s": ours_s, "backend": backend, "ngeom": int(model.ngeom)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=600, help="rendered env steps to time")
    ap.add_argument("--state-steps", type=int, default=6000, help="state-only env steps to time")
    ap.add_argument("--episodes", type=int, default=6, help="state-only episodes to replay")
    ap.add_argument("--pedestrians", type=int, default=20)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--cores", type=int, default=1, help="pin to this many cores (0: leave as is)")
    args = ap.parse_args()
    if args.cores and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(sorted(os.sched_getaffinity(0))[: args.cores]))
    os.environ.setdefault("LP_NUM_THREADS", str(max(args.cores, 1) if args.cores > 1 else 0))

    bare = bench_bare_render(args.pedestrians, args.width, args.height)
    rendered = bench_env(True, args.steps, args.pedestrians, args.width, args.height)
    state = bench_env(False, args.state_steps, args.pedestrians, args.width, args.height)
    replay = bench_state_replay(args.episodes, args.pedestrians)
    cams = f"3 x {args.width}x{args.height}"
    print(f"backend {bare['backend']}, {args.pedestrians} background pedestrians, mixed route, "
          f"cores {len(os.sched_getaffinity(0))}, scene geoms {bare['ngeom']}")
    rows = [
        (f"env.step, {cams} cameras", rendered["step_s"], "goal >= 150/s"),
        ("env.step, state only (replayed actions)", replay, "goal >= 5000/s"),
        ("env.step, state only (expert interleaved)", state["step_s"], "caches shared with the expert"),
        ("expert act + env.step, state only", state["step_s"] + state["act_s"], "an expert-only rollout"),
        (f"bare mujoco.Renderer, {cams}", bare["bare_s"], "stock API, same scene"),
        (f"our renderer alone, {cams}", bare["ours_render_s"], "one buffer, three viewports"),
        ("expert act (not in env.step)", state["act_s"], ""),
        ("takeover gate's check of an action", state["gate_s"], "every learner step"),
    ]
    print(f"{'what':44s} {'ms':>8s} {'per s':>9s}")
    for name, sec, note in rows:
        print(f"{name:44s} {sec * 1e3:8.3f} {1 / sec:9.0f}   {note}")
    print(f"ratio env.step (rendered) / bare render: {rendered['step_s'] / bare['bare_s']:.2f}")
    print(f"ratio env.step (rendered) / our render:  {rendered['step_s'] / bare['ours_render_s']:.2f}")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
