"""Labels shared across the data path: sub-tasks and episode outcomes.

Sub-tasks are an ``IntEnum`` so they can be stored in arrays and used as class indices by the
meta-controller; their ``slug`` is the name used in files and on the command line.
"""

from __future__ import annotations

import enum


class SubTask(enum.IntEnum):
    """The paper's four navigation sub-tasks, the meta-controller's classes."""

    PATH_FOLLOWING = 0
    CONFRONTING = 1
    PEDESTRIAN_FOLLOWING = 2
    CROSSING = 3

    @property
    def slug(self) -> str:
        return self.name.lower()


# the paper's two measures (section V): successful attempts for these sub-tasks...
# the car's cameras, as the store, the simulator and the car name them
CAMERAS = ("left", "center", "right")

SUCCESS_TASKS = (SubTask.CONFRONTING.slug, SubTask.CROSSING.slug)
# ...and time without intervention for these
TWI_TASKS = (SubTask.PATH_FOLLOWING.slug, SubTask.PEDESTRIAN_FOLLOWING.slug)


class Outcome(enum.StrEnum):
    """How an episode ended: exactly one of these.

    ``violation`` is an encounter rule broken without contact (too little clearance to a walker or
    crosser, overtaking or losing the leader); ``off_path`` is the car's centre leaving the paved path.
    """

    SUCCESS = "success"
    COLLISION = "collision"
    OFF_PATH = "off_path"
    VIOLATION = "violation"
    TIMEOUT = "timeout"


class Driver(enum.IntEnum):
    """Who was driving at a frame."""

    EXPERT = 0
    LEARNER = 1


class Source(enum.StrEnum):
    """How an episode in the store was made (its ``source`` in meta.json)."""

    EXPERT = "expert"  # demonstrations: the expert drove and labelled every frame
    LFI = "lfi"  # learn-from-intervention: the learner drove, the expert took over
    DAGGER = "dagger"  # DAgger: a beta mixture drove, the expert labelled every state
    HG_DAGGER = "hg_dagger"  # HG-DAgger: the learner drove, the expert's corrective segments were kept
    SIRIUS = "sirius"  # as lfi, pre-intervention steps down-weighted instead of relabelled
    DONKEYCAR = "donkeycar"  # imported from a Donkeycar tub: a person drove, or the car's own pilot (learner)
