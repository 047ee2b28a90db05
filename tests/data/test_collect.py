import subprocess
import sys

import numpy as np
import pyarrow as pa

from crowdpilot.data.collect import collect_expert
from crowdpilot.data.store import EpisodeStore, summarize
from crowdpilot.labels import Driver, SubTask
from crowdpilot.sim.scenarios import Scenario, ScenarioConfig
from crowdpilot.sim.world import WorldConfig


def test_collect_records_expert_frames_and_resumes(tmp_path, monkeypatch):
    store = EpisodeStore.create(tmp_path / "demos", 32, 24)
    world = WorldConfig(scenario=ScenarioConfig(n_background=2))
    ids = collect_expert(store, [Scenario.CROSSING, Scenario.PATH_FOLLOWING], ["test-1"], 2, seed=5, world=world)
    assert ids == ["ep-000000", "ep-000001"]
    meta = store.verify("ep-000000")
    assert (meta["scenario"], meta["seed"], meta["region"], meta["outcome"]) == ("crossing", 5, "test-1", "success")
    table = store.frames("ep-000000")
    n = table.num_rows
    assert n == meta["n_frames"] == round(meta["metrics"]["time_s"] / 0.1)
    assert set(table.column("driver").to_pylist()) == {int(Driver.EXPERT)}
    assert set(table.column("subtask_expert").to_pylist()) == {int(SubTask.PATH_FOLLOWING), int(SubTask.CROSSING)}
    exp = table.column("expert_speed_mps").to_numpy()
    assert np.array_equal(exp, table.column("executed_speed_mps").to_numpy())
    assert exp.min() < 0.3  # yielded to the crosser
    assert np.allclose(np.diff(table.column("timestamp_s").to_numpy()), 0.1)
    assert store.images("ep-000000", "left").shape == (n, 24, 32, 3)
    # the same call again records nothing new; one more episode continues the numbering
    assert collect_expert(store, [Scenario.CROSSING, Scenario.PATH_FOLLOWING], ["test-1"], 2, seed=5,
                          world=world) == []
    assert collect_expert(store, [Scenario.CROSSING, Scenario.PATH_FOLLOWING], ["test-1"], 3, seed=5,
                          world=world) == ["ep-000002"]
    assert summarize(store)["episodes"] == 3
    # a resume in another world or over other regions is refused, naming the field, and writes nothing
    import pytest

    from crowdpilot.errors import ConfigError

    crowd = WorldConfig(scenario=ScenarioConfig(n_background=5))
    with pytest.raises(ConfigError, match=r"episode ep-000000 \(crossing, seed 5\) was collected in another "
                                          r"setting \(world.scenario.n_background: 2 there, 5 now\)"):
        collect_expert(store, [Scenario.CROSSING, Scenario.PATH_FOLLOWING], ["test-1"], 4, seed=5, world=crowd)
    with pytest.raises(ConfigError, match=r"regions: \['test-1'\] there, \['test-2'\] now"):
        collect_expert(store, [Scenario.CROSSING, Scenario.PATH_FOLLOWING], ["test-2"], 4, seed=5, world=world)
    # ... or with another expert: it is part of the world each episode records
    from crowdpilot.expert import ExpertConfig

    assert store.meta("ep-000000")["world"]["expert"]["yield_gain_per_s"] == ExpertConfig().yield_gain_per_s
    other = WorldConfig(scenario=ScenarioConfig(n_background=2), expert=ExpertConfig(yield_gain_per_s=0.5))
    with pytest.raises(ConfigError, match=r"world.expert.yield_gain_per_s: 0.9 there, 0.5 now"):
        collect_expert(store, [Scenario.CROSSING, Scenario.PATH_FOLLOWING], ["test-1"], 4, seed=5, world=other)
    assert summarize(store)["episodes"] == 3
    # an episode recorded before the world carried its expert reads as one of the default expert
    from crowdpilot.config import read_as_now

    recorded = store.meta("ep-000000")["world"]
    older = {k: v for k, v in recorded.items() if k != "expert"}
    assert read_as_now(WorldConfig, older, "x") == recorded and read_as_now(WorldConfig, {"car": 1}, "x") == {"car": 1}
    stored = store.meta
    monkeypatch.setattr(store, "meta", lambda ep: stored(ep) | {"world": older})
    assert collect_expert(store, [Scenario.CROSSING, Scenario.PATH_FOLLOWING], ["test-1"], 3, seed=5,
                          world=world) == []  # resumes as the same setting
    with pytest.raises(ConfigError, match=r"\(world.scenario.n_background: 2 there, 5 now\)"):  # not the expert
        collect_expert(store, [Scenario.CROSSING, Scenario.PATH_FOLLOWING], ["test-1"], 4, seed=5, world=crowd)
    # a count no store could hold is refused before any job is made
    with pytest.raises(ConfigError, match="episodes=1000000000000: within 1..1,000,000"):
        collect_expert(store, [Scenario.CROSSING], ["test-1"], 10**12, seed=5, world=world)


def test_collection_on_worker_processes_stores_what_serial_collection_stores(tmp_path):
    from crowdpilot.drive.parallel import Backend

    world = WorldConfig(scenario=ScenarioConfig(n_background=2))
    stores = []
    for name, backend in (("serial", Backend(kind="serial")), ("local", Backend(kind="local", workers=2))):
        store = EpisodeStore.create(tmp_path / name, 32, 24)
        assert collect_expert(store, [Scenario.CONFRONTING, Scenario.PATH_FOLLOWING, Scenario.CROSSING], ["test-1"],
                              3, seed=2, world=world, backend=backend) == ["ep-000000", "ep-000001", "ep-000002"]
        stores.append(store)
    serial, local = stores
    for ep in serial.episode_ids():
        assert serial.meta(ep)["scenario"] == local.meta(ep)["scenario"]
        a, b = serial.frames(ep), local.frames(ep)
        assert a.schema.equals(b.schema) and a.num_rows == b.num_rows > 0
        for col in a.column_names:  # NaN (no learner) equals NaN here
            assert np.array_equal(a.column(col).to_numpy(zero_copy_only=False),
                                  b.column(col).to_numpy(zero_copy_only=False),
                                  equal_nan=a.schema.field(col).type in (pa.float32(), pa.float64())), col
        for cam in ("left", "center", "right"):
            assert np.array_equal(serial.images(ep, cam), local.images(ep, cam))


def test_collect_and_data_info_commands(tmp_path):
    out = tmp_path / "demos"
    run = [sys.executable, "-m", "crowdpilot.cli"]
    res = subprocess.run([*run, "collect", "--out", str(out), "--episodes", "1", "--scenarios", "confronting",
                          "--width", "32", "--height", "24", "--pedestrians", "0"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "1 new episodes" in res.stdout
    res = subprocess.run([*run, "data", "info", str(out)], capture_output=True, text=True)
    assert res.returncode == 0 and "1 episodes" in res.stdout and "confronting" in res.stdout
    (out / "episodes" / "ep-000000" / "meta.json").write_text("{not json")
    res = subprocess.run([*run, "data", "info", str(out)], capture_output=True, text=True)
    assert res.returncode == 2 and res.stderr.startswith("error: ") and "ep-000000" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_injected_steering_noise_moves_the_car_and_leaves_the_expert_labels(tmp_path):
    from crowdpilot.expert.noise import NoiseInjector, SteeringNoise

    world = WorldConfig(scenario=ScenarioConfig(n_background=2))
    noise = SteeringNoise(rate_per_s=0.5)
    stores = {}
    for name, n in (("clean", SteeringNoise()), ("noisy", noise)):
        stores[name] = EpisodeStore.create(tmp_path / name, 32, 24)
        collect_expert(stores[name], [Scenario.CONFRONTING], ["test-1"], 1, seed=4, world=world, noise=n)
    clean, noisy = (stores[k].frames("ep-000000") for k in ("clean", "noisy"))
    assert "noise" not in stores["clean"].meta("ep-000000")
    assert stores["noisy"].meta("ep-000000")["noise"] == {"rate_per_s": 0.5, "duration_s": [0.5, 1.5],
                                                          "peak_deg": [8.0, 20.0]}
    label = noisy.column("expert_steer_deg").to_numpy()
    executed = noisy.column("executed_steer_deg").to_numpy()
    # what the car executed is the expert's action plus the seed's impulses, frame by frame
    inject = NoiseInjector(noise, 4, dt_s=0.1, max_steer_deg=world.car.max_steer_deg)
    expected = np.array([inject.offset_deg(t) for t in noisy.column("timestamp_s").to_numpy()])
    assert (expected != 0).mean() > 0.2
    np.testing.assert_allclose(executed - label, expected, atol=1e-4)
    assert np.array_equal(noisy.column("executed_speed_mps").to_numpy(), noisy.column("expert_speed_mps").to_numpy())
    # the expert answered the drift: its labels differ from the clean run's once the first impulse moved the car
    first = int(np.flatnonzero(expected)[0])
    n = min(clean.num_rows, noisy.num_rows)
    assert np.array_equal(clean.column("expert_steer_deg").to_numpy()[:first + 1], label[:first + 1])
    assert not np.allclose(clean.column("expert_steer_deg").to_numpy()[first + 1:n], label[first + 1:n])
    # a noisy collection into the clean store is new episodes, not a resume of the clean ones; rerun, it resumes
    for _ in range(2):
        assert collect_expert(stores["clean"], [Scenario.CONFRONTING], ["test-1"], 1, seed=4, world=world,
                              noise=noise) == (["ep-000001"] if _ == 0 else [])
    assert stores["clean"].meta("ep-000001")["noise"]["rate_per_s"] == 0.5


def test_a_late_bypass_is_driven_late_and_labelled_by_the_nominal_expert(tmp_path):
    from crowdpilot.expert.noise import LateBypass

    world = WorldConfig(scenario=ScenarioConfig(n_background=0))
    late = LateBypass(share=1.0, start_m=(4.0, 4.0))
    stores = {}
    for name, lb in (("nominal", LateBypass()), ("late", late)):
        stores[name] = EpisodeStore.create(tmp_path / name, 32, 24)
        collect_expert(stores[name], [Scenario.CONFRONTING], ["test-1"], 1, seed=4, world=world, late=lb)
    assert "late_bypass" not in stores["nominal"].meta("ep-000000")
    assert stores["late"].meta("ep-000000")["late_bypass"] == {"share": 1.0, "start_m": [4.0, 4.0]}
    nominal, driven = (stores[k].frames("ep-000000") for k in ("nominal", "late"))
    assert np.array_equal(nominal.column("executed_steer_deg").to_numpy(),
                          nominal.column("expert_steer_deg").to_numpy())
    label = driven.column("expert_steer_deg").to_numpy()
    executed = driven.column("executed_steer_deg").to_numpy()
    # before the late bypass starts the car holds the centre line while the label already swerves
    late_frames = np.flatnonzero((np.abs(label) > 5.0) & (np.abs(executed) < 2.0))
    assert len(late_frames) >= 5
    # the same drive as the nominal episode until the nominal expert decides (the first late frame),
    # which the late one does not execute: the labels part on the frame after
    n = min(nominal.num_rows, driven.num_rows)
    first = int(np.flatnonzero(nominal.column("expert_steer_deg").to_numpy()[:n] != label[:n])[0])
    assert first == late_frames[0] + 1
    # a late collection into the nominal store is a new episode, not a resume; rerun, it resumes
    for k in range(2):
        assert collect_expert(stores["nominal"], [Scenario.CONFRONTING], ["test-1"], 1, seed=4, world=world,
                              late=late) == (["ep-000001"] if k == 0 else [])


def test_two_collections_into_one_store_at_once_one_is_refused_at_start(tmp_path):
    """`crowdpilot collect` twice into the same store at the same time: the second is refused with one
    line naming the first, which lands its episodes whole; nothing is recorded twice."""
    import time

    from crowdpilot.sim.scene import CameraRig

    out = tmp_path / "demos"
    args = [sys.executable, "-m", "crowdpilot.cli", "collect", "--out", str(out), "--episodes", "3", "--scenarios",
            "path_following", "--regions", "train-1", "--width", "32", "--height", "24", "--pedestrians", "0",
            "--workers", "1"]
    first = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lock = out / ".collection.lock"
        deadline = time.monotonic() + 120
        while not (lock.exists() and lock.read_text().startswith(f"pid {first.pid}:")):  # the first holds it
            assert first.poll() is None and time.monotonic() < deadline, first.communicate()
            time.sleep(0.05)
        second = subprocess.run(args, capture_output=True, text=True, timeout=300)
        assert first.poll() is None, "the first collection ended before the second was refused: no overlap shown"
        stdout, stderr = first.communicate(timeout=600)
    finally:
        first.kill()
    assert second.returncode == 2, second.stderr
    line = second.stderr.strip()
    assert len(line.splitlines()) == 1 and "Traceback" not in line
    assert line.startswith(f"error: {out}: another collection is writing to this store (pid {first.pid}: "
                           "collecting 3 expert episodes from seed 0)")
    assert first.returncode == 0, stderr
    assert "3 new episodes (0 already there)" in stdout
    store = EpisodeStore.open(out)
    assert store.episode_ids() == ["ep-000000", "ep-000001", "ep-000002"] and store.unfinished() == []
    assert [store.verify(ep)["seed"] for ep in store.episode_ids()] == [0, 1, 2]
    # the refused one, run again, finds the episodes there
    world = WorldConfig(scenario=ScenarioConfig(n_background=0))
    assert collect_expert(store, [Scenario.PATH_FOLLOWING], ["train-1"], 3, 0, world, CameraRig(32, 24)) == []
