"""The drive loop's recorder: one episode's ticks as episode-store frames, the simulator's or the car's.

The same recorder serves both worlds. A simulator tick's ``info`` carries the privileged ``state``
(its time, and the scene targets kept in ``state.parquet``); the car's world
(:class:`crowdpilot.robot.world.CarWorld`) gives instead ``t_s`` (seconds since the episode's
start) and each camera's capture time in ``stamps`` (on the same clock); what else the car
records per frame (the transmitter, the pulses, the timing) is its world's ``steps``, kept in the
episode's ``robot.parquet``. The method's labeller (``crowdpilot.learning.methods``) sets the targets as
frames arrive: on a takeover the learner's last L frames are relabelled towards the correction.
"""

from __future__ import annotations

from crowdpilot.data.store import CAMERAS, NAN, Frame
from crowdpilot.drive.loop import Tick


class EpisodeRecorder:
    """Collects one episode's ticks as store frames; the method's labeller sets their targets."""

    def __init__(self, labeller):
        self.labeller = labeller
        self.frames: list[Frame] = []
        self.images: list[dict] = []
        self.targets: list = []  # SceneTargets per frame (simulator episodes only)

    def __call__(self, tick: Tick) -> None:
        info = tick.info
        state = info.get("state")
        t = info["t_s"] if "t_s" in info else state.t_s
        stamps = info.get("stamps") or {}
        learner = tick.learner
        # an intervening expert's silence stays in the store as it is: no action (NaN), no mu* (-1)
        expert_steer, expert_speed = tick.expert_action if tick.expert_action is not None else (NAN, NAN)
        frame = Frame(timestamp_s=t, speed_mps=float(tick.obs["speed"][0]),
                      expert_steer_deg=expert_steer, expert_speed_mps=expert_speed,
                      executed_steer_deg=tick.executed[0], executed_speed_mps=tick.executed[1],
                      driver=int(tick.driver),
                      subtask_expert=-1 if tick.subtask_expert is None else int(tick.subtask_expert),
                      intervention=tick.intervention, t_left_s=stamps.get("left", t),
                      t_center_s=stamps.get("center", t), t_right_s=stamps.get("right", t))
        if learner is not None:
            frame.learner_steer_deg, frame.learner_speed_mps = learner.steer_deg, learner.speed_mps
            frame.subtask_learner = int(learner.subtask)
        self.frames.append(frame)
        self.images.append({c: tick.obs[c] for c in CAMERAS})
        if state is not None:
            from crowdpilot.sim.privileged import scene_targets

            self.targets.append(scene_targets(state))
        self.labeller(self.frames, tick)
