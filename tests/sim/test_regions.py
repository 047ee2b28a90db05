import pytest

from crowdpilot.errors import ConfigError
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
])
def test_bad_region_files_name_file_field_and_value(tmp_path, body, message):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(ConfigError, match=message) as info:
        load_region_file(path)
    assert str(path) in str(info.value)
