"""The benchmark scripts' variants are valid settings: a misspelt field or a refused value fails
here, not an hour into a run."""

import dataclasses
import importlib.util
from pathlib import Path

import pytest

from crowdpilot.experiment import ExperimentConfig

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


DAGGER_ABLATION = _script("dagger_ablation")


@pytest.mark.parametrize("name", list(DAGGER_ABLATION.VARIANTS))
def test_every_dagger_ablation_variant_loads_over_the_demos_dagger_table(name):
    demo = ExperimentConfig().dagger
    cfg = DAGGER_ABLATION.variant_config(dataclasses.asdict(demo), name, 2)
    assert cfg.seed == 2 and cfg.train.seed == 2
    changed = {f.name for f in dataclasses.fields(cfg) if getattr(cfg, f.name) != getattr(demo, f.name)}
    # exactly the fields the variant names change (the seeds aside), [dagger.train] merged not replaced
    assert changed - {"seed", "train"} == set(DAGGER_ABLATION.VARIANTS[name]) - {"train"}
    assert cfg.train == dataclasses.replace(demo.train, seed=2, **DAGGER_ABLATION.VARIANTS[name].get("train", {}))


def test_an_unknown_field_in_a_variant_is_refused_by_name(monkeypatch):
    from crowdpilot.errors import ConfigError

    monkeypatch.setitem(DAGGER_ABLATION.VARIANTS, "typo", {"backtrak_length": 5})
    with pytest.raises(ConfigError, match="variant typo, seed 0.*backtrak_length"):
        DAGGER_ABLATION.variant_config(dataclasses.asdict(ExperimentConfig().dagger), "typo", 0)


ABLATION = _script("ablation")


def _leaves(table: dict, prefix: str = ""):
    for key, value in table.items():
        if isinstance(value, dict):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


@pytest.mark.parametrize("name", list(ABLATION.VARIANTS))
def test_every_ablation_variant_loads_over_the_demo_and_sets_what_it_names(name):
    cfg = ABLATION.variant_config(ExperimentConfig(), name)
    for path, value in _leaves(ABLATION.VARIANTS[name]):
        got = cfg
        for part in path.split("."):
            got = getattr(got, part)
        assert got == (tuple(value) if isinstance(value, list) else value), path
    # every table and field the variant does not name stays the demo's
    demo = ExperimentConfig()
    for f in dataclasses.fields(cfg):
        if f.name not in ABLATION.VARIANTS[name]:
            assert getattr(cfg, f.name) == getattr(demo, f.name), f.name
