from collections import Counter

import numpy as np
import pytest

from crowdpilot.errors import ConfigError
from crowdpilot.sim.campus import generate_campus
from crowdpilot.sim.regions import all_regions, get_region, load_region_file, region_names


def test_at_least_four_train_and_four_test_regions_that_differ():
    train, test = region_names("train"), region_names("test")
    assert len(train) >= 4 and len(test) >= 4
    looks = {(r.appearance.path_rgb, r.appearance.grass_rgb, r.lighting.elevation_deg) for r in all_regions().values()}
    assert len(looks) == len(train) + len(test)
    widths_test = {get_region(n).layout.path_width_m for n in test}
    widths_train = {get_region(n).layout.path_width_m for n in train}
    assert not widths_test & widths_train


def test_a_user_region_is_a_toml_file(tmp_path, monkeypatch):
    (tmp_path / "my-road.toml").write_text('split = "test"\n[layout]\npath_width_m = [2.0, 2.0]\n')
    monkeypatch.setenv("CROWDPILOT_REGIONS", str(tmp_path))
    assert "my-road" in region_names("test")
    assert get_region("my-road").layout.path_width_m == (2.0, 2.0)


@pytest.mark.parametrize("body, message", [
    ('split = "val"\n', "split='val': one of train, test"),
    ('split = "train"\n[layout]\npath_width = 2\n', "unknown field 'path_width'"),
    ('split = "train"\n[layout]\npath_width_m = [3.0, 2.0]\n', "layout.path_width_m=\\(3.0, 2.0\\)"),
    ('split = "train"\n[appearance]\npath_rgb = [1.0, 2.0, 0.0]\n', "appearance.path_rgb"),
    ('split = "train"\n[lighting]\ndiffuse = "bright"\n', "lighting.diffuse='bright': expected a number"),
    ('split = "train"\nname = [\n', "not valid TOML"),
    ('split = "train"\n[layout]\ncrossing_fraction = 1.5\n', "layout.crossing_fraction=1.5: within 0..1"),
    ('split = "train"\n[randomize]\ncolour = 1.5\n', "randomize.colour=1.5: within 0..0.9"),
    ('split = "train"\n[randomize]\nsun = "yes"\n', "randomize.sun"),
])
def test_bad_region_files_name_file_field_and_value(tmp_path, body, message):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(ConfigError, match=message) as info:
        load_region_file(path)
    assert str(path) in str(info.value)


def _crossings(campus) -> tuple[int, int]:
    """(side paths through both sides, side paths on one side) of a layout."""
    per_s = Counter(round(p.s_m, 9) for p in campus.side_paths)
    return sum(n == 2 for n in per_s.values()), sum(n == 1 for n in per_s.values())


def test_training_roads_cross_paths_where_nobody_crosses():
    # without them the only crossing paths are the crossing walkers' corridors, and the
    # meta-controller can name "crossing" from the paving alone
    for name in region_names("train"):
        both = sum(_crossings(generate_campus(get_region(name), np.random.default_rng(s), 60.0))[0] for s in range(3))
        assert both >= 2, name
    for name in region_names("test"):  # crossing_fraction 0: branches on one side only
        assert _crossings(generate_campus(get_region(name), np.random.default_rng(0), 60.0))[0] == 0


def test_side_paths_closer_than_4_m_are_laid_from_the_first_spacing():
    import dataclasses

    base = get_region("train-1")
    region = dataclasses.replace(base, layout=dataclasses.replace(base.layout, side_path_spacing_m=2.0))
    c = generate_campus(region, np.random.default_rng(0), 40.0)
    starts = sorted({round(p.s_m, 6) for p in c.side_paths})
    assert len(starts) >= 5 and starts[0] >= 2.0
    gaps = np.diff(starts)
    assert gaps.min() >= 0.7 * 2.0 - 1e-9  # 0.7..1.3 spacings apart where nothing keeps them clear


def test_test_road_layouts_are_pinned():
    # a test road's layout depends on its seed alone, so evaluations stay comparable across versions
    c = generate_campus(get_region("test-3"), np.random.default_rng(7))
    assert [(round(p.s_m, 3), p.side, round(p.width_m, 3)) for p in c.side_paths] == [
        (8.978, 1, 1.876), (18.637, -1, 1.529), (25.802, 1, 1.768), (32.34, -1, 1.709)]
    assert len(c.obstacles) == 15 and len(c.walls) == 0


def test_training_looks_are_drawn_per_episode_and_test_looks_are_fixed():
    from dataclasses import replace

    from crowdpilot.sim.regions import Randomization
    from crowdpilot.sim.scenarios import Scenario
    from crowdpilot.sim.world import World

    assert all(get_region(n).randomize.active for n in region_names("train"))
    assert not any(get_region(n).randomize.active for n in region_names("test"))
    region = get_region("train-1")
    looks = [World(Scenario.CROSSING, region, seed).region for seed in (0, 1, 0)]
    assert looks[0] == looks[2] and looks[0] != looks[1]  # one look per episode seed
    a, base = looks[0].appearance, region.appearance
    assert a.path_rgb != base.path_rgb and looks[0].lighting != region.lighting
    for k in range(3):  # one gain per channel for a pair: the paving keeps its contrast
        assert a.path_rgb2[k] / a.path_rgb[k] == pytest.approx(base.path_rgb2[k] / base.path_rgb[k])
        assert 0.7 - 1e-9 <= a.grass_rgb[k] / base.grass_rgb[k] <= 1.3 + 1e-9
    assert 15 <= looks[0].lighting.elevation_deg <= 85
    # the look has its own random stream: the layout and the people are those of the fixed look
    fixed = World(Scenario.CROSSING, replace(region, randomize=Randomization()), 0)
    drawn = World(Scenario.CROSSING, region, 0)
    assert np.array_equal(fixed.campus.route.xy, drawn.campus.route.xy)
    assert fixed.campus.obstacles == drawn.campus.obstacles and fixed.campus.side_paths == drawn.campus.side_paths
    assert np.array_equal(fixed.crowd.positions, drawn.crowd.positions)
    assert fixed.region.appearance == region.appearance
