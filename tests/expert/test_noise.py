import numpy as np
import pytest

from crowdpilot.errors import ConfigError
from crowdpilot.expert.noise import NoiseInjector, SteeringNoise


def _offsets(cfg: SteeringNoise, seed: int, steps: int) -> np.ndarray:
    inject = NoiseInjector(cfg, seed, dt_s=0.1, max_steer_deg=50.0)
    return np.array([inject.offset_deg(0.1 * k) for k in range(steps)])


def test_impulses_are_triangles_within_the_drawn_ranges():
    cfg = SteeringNoise(rate_per_s=0.5, duration_s=(1.0, 1.0), peak_deg=(10.0, 10.0))
    off = _offsets(cfg, seed=3, steps=2000)
    assert np.abs(off).max() == pytest.approx(10.0)  # the peak, reached at the midpoint (0.5 s of 1 s)
    starts = np.flatnonzero((off[1:] != 0) & (off[:-1] == 0)) + 1
    assert 40 < len(starts) < 120  # 0.5 per second while idle, over 200 s with a second each
    for s in starts[:-1]:
        # 0 at its start (the step before), up by 2 degrees a step (10 over 0.5 s), back to 0 at 1 s
        assert np.allclose(np.abs(off[s - 1:s + 10]), [0, 2, 4, 6, 8, 10, 8, 6, 4, 2, 0], atol=1e-6)
        assert len(set(np.sign(off[s:s + 9]))) == 1  # one side per impulse
    assert (off > 0).any() and (off < 0).any()  # both sides occur


def test_no_rate_no_noise_and_the_seed_alone_draws_the_impulses():
    assert not _offsets(SteeringNoise(), seed=1, steps=500).any()
    cfg = SteeringNoise(rate_per_s=0.3)
    a, b, c = _offsets(cfg, 7, 600), _offsets(cfg, 7, 600), _offsets(cfg, 8, 600)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.abs(a).max() <= 20.0 and 8.0 * 0.2 <= np.abs(a[a != 0]).max()
    inject = NoiseInjector(SteeringNoise(rate_per_s=10.0, peak_deg=(20.0, 20.0)), 0, 0.1, max_steer_deg=25.0)
    executed = [inject(0.1 * k, (15.0, 0.8)) for k in range(50)]
    assert max(s for s, _ in executed) == 25.0 and {v for _, v in executed} == {0.8}  # clipped; speed untouched


@pytest.mark.parametrize("field, value", [("rate_per_s", -0.1), ("duration_s", (0.0, 1.0)),
                                          ("duration_s", (2.0, 1.0)), ("peak_deg", (-1.0, 5.0))])
def test_bad_noise_settings_name_the_field(field, value):
    with pytest.raises(ConfigError, match=f"noise.{field}="):
        SteeringNoise(**{field: value})


def test_late_bypass_draws_per_episode_from_the_seed_alone():
    from crowdpilot.expert.noise import LateBypass

    assert LateBypass().draw(3) is None and not LateBypass().active
    late = LateBypass(share=0.5, start_m=(5.0, 9.0))
    draws = [late.draw(s) for s in range(400)]
    assert draws == [late.draw(s) for s in range(400)]  # repeatable
    drawn = [d for d in draws if d is not None]
    assert 150 < len(drawn) < 250  # half of the episodes
    assert min(drawn) >= 5.0 and max(drawn) <= 9.0 and max(drawn) - min(drawn) > 3.5
    assert all(LateBypass(share=1.0, start_m=(4.0, 4.0)).draw(s) == 4.0 for s in range(20))


@pytest.mark.parametrize("field, value", [("share", -0.1), ("share", 1.5), ("start_m", (0.0, 5.0)),
                                          ("start_m", (6.0, 5.0))])
def test_bad_late_bypass_settings_name_the_field(field, value):
    from crowdpilot.expert.noise import LateBypass

    with pytest.raises(ConfigError, match=f"late_bypass.{field}="):
        LateBypass(**{field: value})
