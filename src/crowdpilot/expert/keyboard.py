"""A person at a keyboard or gamepad as the intervening expert, in a pygame window (the ``keyboard`` extra).

The window shows the three camera views of the step, the meta-controller's choice (with its
probability), who drives and what the person names; the person answers through the
:class:`~crowdpilot.expert.contract.ExpertInput` contract:

========================  ==============================================  =================================
                          keyboard                                        gamepad (SDL joystick numbering)
========================  ==============================================  =================================
take over                 hold Space                                      hold button 4 (LB on an Xbox pad)
steer (left positive)     Left / Right: the wheel turns at                right stick across (axis 3): full
                          ``steer_rate_dps`` while held and returns to    deflection ``max_steer_deg``
                          straight at ``centre_rate_dps`` when neither is
speed                     Up / Down: faster / slower at                   left stick forward (axis 1): full
                          ``speed_rate_mps2``, kept when neither is       ``max_speed_mps``; centred: stop
name the sub-task         hold 1 path following, 2 confronting,           hold buttons 0..3 (A, B, X, Y)
                          3 pedestrian following, 4 crossing
stop the session          Escape, or close the window                     -
========================  ==============================================  =================================

A keyboard takeover starts from the action executed at the step before (the car's steering and
speed carry on until the keys move them), so its first steps ramp towards the correction: the
backtrack reads the correction on the ``correction_ticks``-th step of holding (3, 0.3 s at 10 Hz;
see :class:`~crowdpilot.learning.methods.Backtracking`). The stick gives its action at once. The
device keeps the held keys, buttons and axes from pygame's events, not from ``key.get_pressed``,
so events posted by a test (``SDL_VIDEODRIVER=dummy``) drive it as a person would. With
``realtime`` each poll waits out the rest of the step's ``1 / fps`` seconds, so the simulator runs
at the car's rate.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from crowdpilot.config import require, require_positive
from crowdpilot.errors import DeviceError, ExpertStopped
from crowdpilot.expert.contract import ExpertInput, ExpertView
from crowdpilot.labels import SubTask

_INSTALL = "pip install 'crowdpilot[keyboard]'"
CAMERA_ORDER = ("left", "center", "right")


@dataclass(frozen=True)
class KeyboardConfig:
    """The device's mapping and window (degrees, m/s, seconds, pixels; SDL joystick numbers)."""

    max_steer_deg: float = 50.0  # the car's steering range (CarConfig.max_steer_deg)
    max_speed_mps: float = 1.5  # the car's speed range (CarConfig.max_speed_mps)
    steer_rate_dps: float = 150.0  # a held arrow turns the wheel this fast
    centre_rate_dps: float = 200.0  # with neither arrow held the wheel returns to straight this fast
    speed_rate_mps2: float = 1.5  # a held Up / Down changes the speed this fast
    takeover_button: int = 4
    subtask_buttons: tuple[int, int, int, int] = (0, 1, 2, 3)  # path following, confronting, following, crossing
    steer_axis: int = 3
    speed_axis: int = 1
    deadzone: float = 0.08  # stick deflections below this read as centred
    correction_ticks: int = 3  # steps of holding that make the correction the backtrack reads
    fps: float = 10.0  # the car's rate: 1 / dt_s
    realtime: bool = True  # pace the polls at fps (off: as fast as the simulator runs, for tests)
    scale: int = 4  # each camera image is drawn this many times its size

    def __post_init__(self) -> None:
        require_positive(self, "keyboard", ("max_steer_deg", "max_speed_mps", "steer_rate_dps", "centre_rate_dps",
                                            "speed_rate_mps2", "fps"))
        require(self.correction_ticks >= 1, "keyboard.correction_ticks", self.correction_ticks, "at least 1")
        require(self.scale >= 1, "keyboard.scale", self.scale, "at least 1")
        require(0.0 <= self.deadzone < 1.0, "keyboard.deadzone", self.deadzone, "within 0..1 (1 excluded)")
        require(len(self.subtask_buttons) == len(SubTask), "keyboard.subtask_buttons", self.subtask_buttons,
                f"one button per sub-task ({len(SubTask)})")


def _pygame():
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
    except ImportError:
        raise DeviceError(f"the keyboard expert needs pygame: {_INSTALL}") from None
    return pygame


class KeyboardExpert:
    """The intervening expert at a keyboard or gamepad (see the module docstring); ``close()`` (or a
    ``with`` block) closes its window."""

    def __init__(self, cfg: KeyboardConfig = KeyboardConfig()):
        self.cfg = cfg
        self.correction_ticks = cfg.correction_ticks
        pg = self._pg = _pygame()
        try:
            pg.display.init()
        except pg.error as exc:
            raise DeviceError(f"pygame cannot open a window ({exc}); run it on a desktop, or set "
                              "SDL_VIDEODRIVER=dummy for a window nobody sees") from None
        pg.font.init()
        pg.joystick.init()
        self._pads = [pg.joystick.Joystick(i) for i in range(pg.joystick.get_count())]
        self._font = pg.font.Font(None, 20)
        self._clock = pg.time.Clock()
        self._screen = None
        self._keys: set[int] = set()
        self._buttons: set[int] = set()
        self._axes: dict[int, float] = {}
        self._named: list[SubTask] = []  # held namings, the latest last
        self._steer_deg = 0.0
        self._speed_mps = 0.0
        self._holding = False
        self._key_names = {pg.K_1: SubTask(0), pg.K_2: SubTask(1), pg.K_3: SubTask(2), pg.K_4: SubTask(3),
                           pg.K_KP1: SubTask(0), pg.K_KP2: SubTask(1), pg.K_KP3: SubTask(2), pg.K_KP4: SubTask(3)}

    # -- the contract -----------------------------------------------------------------------------
    def reset(self) -> None:
        """Before each episode: nothing held over from the last one but the keys still down."""
        self._holding = False

    def poll(self, view: ExpertView) -> ExpertInput:
        """Read the events since the last step, draw the step, and say what the person does now."""
        self._read_events()
        pad = self.cfg.takeover_button in self._buttons
        holding = pad or self._pg.K_SPACE in self._keys
        if holding and not self._holding:  # from where the car is
            last = view.last_action or (0.0, float(view.obs["speed"][0]) if "speed" in view.obs else 0.0)
            self._steer_deg, self._speed_mps = last
        self._holding = holding
        action = None
        if holding:
            action = self._stick() if pad else self._keyboard()
            self._steer_deg, self._speed_mps = action
        subtask = self._named[-1] if self._named else None
        reason = f"{'gamepad' if pad else 'keyboard'}: the person took over"
        said = ExpertInput(holding, action, subtask, reason)
        self._draw(view, said)
        if self.cfg.realtime:
            self._clock.tick(self.cfg.fps)
        return said

    def close(self) -> None:
        self._pg.display.quit()

    def __enter__(self) -> KeyboardExpert:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- inputs -----------------------------------------------------------------------------------
    def _read_events(self) -> None:
        pg = self._pg
        for event in pg.event.get():
            if event.type == pg.QUIT or (event.type == pg.KEYDOWN and event.key == pg.K_ESCAPE):
                raise ExpertStopped("the person stopped the session (window closed or Escape)")
            if event.type == pg.KEYDOWN:
                self._keys.add(event.key)
                self._name(self._key_names.get(event.key), True)
            elif event.type == pg.KEYUP:
                self._keys.discard(event.key)
                self._name(self._key_names.get(event.key), False)
            elif event.type == pg.JOYBUTTONDOWN:
                self._buttons.add(event.button)
                self._name(self._button_name(event.button), True)
            elif event.type == pg.JOYBUTTONUP:
                self._buttons.discard(event.button)
                self._name(self._button_name(event.button), False)
            elif event.type == pg.JOYAXISMOTION:
                self._axes[event.axis] = float(event.value)
            elif event.type == pg.JOYDEVICEADDED:
                self._pads.append(pg.joystick.Joystick(event.device_index))

    def _button_name(self, button: int) -> SubTask | None:
        buttons = self.cfg.subtask_buttons
        return SubTask(buttons.index(button)) if button in buttons else None

    def _name(self, subtask: SubTask | None, down: bool) -> None:
        if subtask is None:
            return
        if subtask in self._named:
            self._named.remove(subtask)
        if down:
            self._named.append(subtask)

    def _keyboard(self) -> tuple[float, float]:
        """The ramped action: this step's key states applied to the last step's action."""
        cfg, pg, dt = self.cfg, self._pg, 1.0 / self.cfg.fps
        turn = (pg.K_LEFT in self._keys) - (pg.K_RIGHT in self._keys)
        steer = self._steer_deg
        if turn:
            steer += turn * cfg.steer_rate_dps * dt
        else:
            steer -= math.copysign(min(abs(steer), cfg.centre_rate_dps * dt), steer)
        faster = (pg.K_UP in self._keys) - (pg.K_DOWN in self._keys)
        speed = self._speed_mps + faster * cfg.speed_rate_mps2 * dt
        return (float(np.clip(steer, -cfg.max_steer_deg, cfg.max_steer_deg)),
                float(np.clip(speed, 0.0, cfg.max_speed_mps)))

    def _stick(self) -> tuple[float, float]:
        """The stick's action: right stick across steers (right is negative), left stick forward is speed."""
        cfg = self.cfg

        def axis(i: int) -> float:
            v = self._axes.get(i, 0.0)
            return 0.0 if abs(v) < cfg.deadzone or not math.isfinite(v) else float(np.clip(v, -1.0, 1.0))

        return -axis(cfg.steer_axis) * cfg.max_steer_deg, max(0.0, -axis(cfg.speed_axis)) * cfg.max_speed_mps

    # -- the window -------------------------------------------------------------------------------
    def _draw(self, view: ExpertView, said: ExpertInput) -> None:
        pg, s = self._pg, self.cfg.scale
        images = [view.obs[c] for c in CAMERA_ORDER if isinstance(view.obs.get(c), np.ndarray)]
        h, w = images[0].shape[:2] if images else (48, 64)
        size = (max(3 * w * s, 640), h * s + 96)
        if self._screen is None or self._screen.get_size() != size:
            self._screen = pg.display.set_mode(size)
            pg.display.set_caption("crowdpilot: hold Space to take over")
        screen = self._screen
        screen.fill((24, 24, 24))
        for k, img in enumerate(images):
            surface = pg.image.frombuffer(np.ascontiguousarray(img[..., :3]).tobytes(), (w, h), "RGB")
            screen.blit(pg.transform.scale(surface, (w * s, h * s)), (k * w * s, 0))
        for k, line in enumerate(self._lines(view, said)):
            text, colour = line
            screen.blit(self._font.render(text, True, colour), (8, h * s + 6 + 18 * k))
        pg.display.flip()

    def _lines(self, view: ExpertView, said: ExpertInput) -> list[tuple[str, tuple[int, int, int]]]:
        learner = view.learner
        if learner is not None:
            p = learner.meta_probs[int(learner.subtask)] if len(learner.meta_probs) > int(learner.subtask) else math.nan
            meta = f"meta-controller: {learner.subtask.slug} ({p:.2f})   its action {learner.steer_deg:+.1f} deg " \
                   f"{learner.speed_mps:.2f} m/s"
        else:
            meta = "meta-controller: -"
        if said.holding:
            steer, speed = said.action
            who = (f"YOU drive: {steer:+.1f} deg {speed:.2f} m/s", (255, 120, 60))
        else:
            who = (f"the learner drives (step {view.index})", (120, 220, 120))
        named = "you name: - (hold 1-4 where it is wrong)" if said.subtask is None else f"you name: {said.subtask.slug}"
        return [(meta, (230, 230, 230)), who, (named, (120, 180, 255)),
                ("Space: take over   arrows: steer / speed   1-4: sub-task   Esc: stop", (150, 150, 150))]
