import subprocess
import sys

import av
import pytest


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "crowdpilot.cli", *args], capture_output=True, text=True,
                          timeout=600, cwd=cwd)


def test_sim_writes_a_video_and_prints_metrics(tmp_path):
    out = tmp_path / "episode.mp4"
    res = _cli("sim", "--scenario", "crossing", "--region", "test-1", "--seed", "3", "--out", str(out),
               "--width", "64", "--height", "48", "--pedestrians", "4")
    assert res.returncode == 0, res.stderr
    assert "success" in res.stdout and "min_surface_distance_m" in res.stdout
    with av.open(str(out)) as container:
        stream = container.streams.video[0]
        frames = sum(1 for _ in container.decode(video=0))
        assert stream.codec_context.name == "h264"
        assert stream.width == 768 and stream.height % 2 == 0
    assert frames > 100  # one per control step, at 10 Hz


@pytest.mark.parametrize("args, message", [
    (("sim", "--scenario", "crossin"), "error: unknown scenario 'crossin'"),
    (("sim", "--region", "nowhere"), "error: unknown region 'nowhere'"),
    (("sim", "--width", "0"), "error: camera.width=0"),
    (("sim", "--pedestrians", "50"), "error: scenario.n_background=50"),
    (("sim", "--out", "video.avi"), "error: --out video.avi"),
])
def test_bad_input_is_one_line_and_exit_2(args, message):
    res = _cli(*args)
    assert res.returncode == 2
    assert res.stderr.strip().startswith(message)
    assert len(res.stderr.strip().splitlines()) == 1
    assert "Traceback" not in res.stderr


def test_regions_lists_both_splits():
    res = _cli("regions")
    assert res.returncode == 0
    assert "train-1" in res.stdout and "test-4" in res.stdout
