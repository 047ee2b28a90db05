"""Shared pieces of the tests: a scripted learner and a road with a known obstacle."""

import pytest

from crowdpilot.labels import SubTask
from crowdpilot.policy.model import PolicyOutput


class StraightLearner:
    """Drives straight at 1 m/s; claims ``wrong`` as its sub-task on odd steps."""

    def __init__(self, wrong: SubTask | None = None):
        self.calls = 0
        self.wrong = wrong

    def __call__(self, frame, subtask):
        self.calls += 1
        g = self.wrong if self.wrong is not None and self.calls % 2 else SubTask.PATH_FOLLOWING
        return PolicyOutput(g, 0.0, 1.0, (0.25,) * 4, (), ())


def straight_region_fixture(tmp_path, monkeypatch):
    (tmp_path / "straight.toml").write_text('split = "train"\n[layout]\nmax_curvature_per_m = 0.0\n'
                                            'tree_spacing_m = 0.0\nwall_fraction = 0.0\n')
    monkeypatch.setenv("CROWDPILOT_REGIONS", str(tmp_path))
    return "straight"


def person_ahead(monkeypatch, s_m: float = 8.0) -> None:
    """Every world gets a person standing ``s_m`` metres ahead on the centre line."""
    from crowdpilot.sim import world as world_mod

    original = world_mod.World.__init__

    def with_person(self, *args, **kwargs):
        kwargs["standing"] = ((s_m, 0.0),)
        original(self, *args, **kwargs)

    monkeypatch.setattr(world_mod.World, "__init__", with_person)


straight_region = pytest.fixture(straight_region_fixture)
