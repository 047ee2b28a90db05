import itertools
import multiprocessing
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from crowdpilot.drive.parallel import Backend, run_jobs, worker_cache
from crowdpilot.errors import ConfigError

# module-scoped fixtures: this module's tests share one worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("drive.test_parallel")


@dataclass(frozen=True)
class Job:
    seed: int
    fail: str = ""  # "", "runtime" or "config"
    sleep_s: float = 0.0
    mark: str = ""  # a file the job creates before it returns
    wait_for: str = ""  # a file the job waits for (then half a second more) before it computes


_factory_calls = 0


def _build() -> str:
    global _factory_calls
    _factory_calls += 1
    return "built"


def compute(job: Job) -> tuple[tuple[float, int], tuple[int, int]]:
    """((a seeded matrix product's sum, torch threads), (pid, cache builds in this process))."""
    assert worker_cache("test_parallel", _build) == "built"
    time.sleep(job.sleep_s)
    if job.wait_for:
        deadline = time.monotonic() + 30
        while not Path(job.wait_for).exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.5)
    if job.mark:
        Path(job.mark).touch()
    if job.fail == "runtime":
        raise ValueError(f"bad seed {job.seed}")
    if job.fail == "config":
        raise ConfigError(f"seed={job.seed}: rejected")
    g = torch.Generator().manual_seed(job.seed)
    a, b = torch.randn(256, 256, generator=g), torch.randn(256, 256, generator=g)
    return (float((a @ b).sum()), torch.get_num_threads()), (os.getpid(), _factory_calls)


JOBS = [Job(seed, sleep_s=0.1) for seed in range(10)]
SERIAL = Backend(kind="serial")
LOCAL = Backend(kind="local", workers=2)
RAY = Backend(kind="ray", ray_address="local", workers=2)


@pytest.fixture(scope="module")
def serial_values():
    threads = torch.get_num_threads()
    results = run_jobs(compute, JOBS, SERIAL)
    assert torch.get_num_threads() == threads  # restored after the run
    return [value for value, _ in results]


def _check(results, calls, serial_values, processes):
    assert [value for value, _ in results] == serial_values  # exactly, and in job order
    assert all(threads == 1 for _, threads in serial_values)
    assert sorted(calls) == list(enumerate(results))  # once per job, with its index
    builds = dict(who for _, who in results)
    assert len(builds) == processes and set(builds.values()) == {1}  # each process built its cache once


def test_serial_runs_in_this_process(serial_values):
    calls = []
    results = run_jobs(compute, JOBS[:3], SERIAL, on_result=lambda i, r: calls.append((i, r)))
    assert [pid for _, (pid, _) in results] == [os.getpid()] * 3
    _check(results, calls, serial_values[:3], 1)


def test_local_matches_serial_over_two_processes(serial_values):
    calls = []
    results = run_jobs(compute, JOBS, LOCAL, on_result=lambda i, r: calls.append((i, r)))
    assert os.getpid() not in {pid for _, (pid, _) in results}
    _check(results, calls, serial_values, 2)
    assert multiprocessing.active_children() == []


@pytest.mark.parametrize("backend", [SERIAL, LOCAL], ids=["serial", "local"])
def test_failing_job_is_named_and_stops_the_rest(backend):
    jobs = [Job(0), Job(1, fail="runtime", sleep_s=0.5), Job(2, sleep_s=30.0)]
    start = time.monotonic()
    with pytest.raises(RuntimeError, match=r"^rollout job 1 \(Job\(seed=1, .*\)\) failed: bad seed 1$"):
        run_jobs(compute, jobs if backend is LOCAL else jobs[:2], backend)
    assert time.monotonic() - start < 15  # the 30 s job was stopped, not waited for
    assert multiprocessing.active_children() == []


@pytest.mark.parametrize("backend", [SERIAL, LOCAL], ids=["serial", "local"])
def test_crowdpilot_error_keeps_its_type_and_message(backend):
    with pytest.raises(ConfigError) as info:
        run_jobs(compute, [Job(0), Job(1, fail="config")], backend)
    assert type(info.value) is ConfigError and str(info.value) == "seed=1: rejected"
    assert "in rollout job 1 (Job(seed=1" in info.value.__notes__[0]


def test_interrupt_stops_the_pool():
    def interrupt(index, result):
        raise KeyboardInterrupt

    start = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        run_jobs(compute, [Job(0), Job(1, sleep_s=30.0)], LOCAL, on_result=interrupt)
    assert time.monotonic() - start < 15
    assert multiprocessing.active_children() == []


_ORPHAN_SCRIPT = textwrap.dedent("""
    import os, sys, time
    from pathlib import Path

    sys.modules["torch"] = None  # neither the caller nor its spawned workers import torch: they start in a second

    from crowdpilot.drive.parallel import Backend, run_jobs

    def report_and_sleep(folder):
        Path(folder, str(os.getpid())).write_text("")
        time.sleep(60)

    if __name__ == "__main__":
        run_jobs(report_and_sleep, [sys.argv[1]] * 2, Backend(kind="local", workers=2))
""")


_HANDBACK_SCRIPT = textwrap.dedent("""
    import sys, time
    sys.modules["torch"] = None

    from crowdpilot.drive.parallel import Backend, run_jobs

    def handback(job):
        time.sleep(job[1])
        return bytes(8 << 20)  # megabytes, as an episode's images are

    if __name__ == "__main__":
        for round_ in range(int(sys.argv[1])):
            got = []
            # the budget is met by the first result, while the other worker hands back its own
            jobs = [(0, 0.0), (1, 0.001 * round_), (2, 0.0), (3, 0.0)]
            run_jobs(handback, jobs, Backend(kind="local", workers=2), on_result=lambda i, r: got.append(i),
                     until=lambda: bool(got))
            print("round", round_, flush=True)
""")


def test_workers_stopped_while_they_hand_back_big_results_do_not_hang_the_caller(tmp_path):
    # results used to come back through the pool's pipe: a worker stopped mid-message left the
    # caller's reader waiting for the rest for ever (this script hung in its first or second round)
    script = tmp_path / "caller.py"
    script.write_text(_HANDBACK_SCRIPT)
    (tmp_path / "tmp").mkdir()
    done = subprocess.run([sys.executable, str(script), "8"], capture_output=True, text=True, timeout=90,
                          env={**os.environ, "TMPDIR": str(tmp_path / "tmp")})
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split("\n")[:8] == [f"round {k}" for k in range(8)]
    assert list((tmp_path / "tmp").iterdir()) == []  # the results of the stopped jobs removed with their folder


def _alive(pid: int) -> bool:
    try:  # a zombie (dead, not yet reaped by whoever adopted it) counts as gone
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_workers_die_with_a_killed_caller(tmp_path, signum):
    script, pids = tmp_path / "caller.py", tmp_path / "pids"
    script.write_text(_ORPHAN_SCRIPT)
    pids.mkdir()
    caller = subprocess.Popen([sys.executable, str(script), str(pids)])
    try:
        deadline = time.monotonic() + 30
        while len(list(pids.iterdir())) < 2:
            assert caller.poll() is None and time.monotonic() < deadline, "the workers never started their jobs"
            time.sleep(0.05)
        workers = [int(p.name) for p in pids.iterdir()]
        assert all(_alive(pid) for pid in workers)
        caller.send_signal(signum)
        assert caller.wait(timeout=10) == (-signal.SIGKILL if signum == signal.SIGKILL else 128 + signal.SIGTERM)
        deadline = time.monotonic() + 5
        while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [pid for pid in workers if _alive(pid)] == []
    finally:
        caller.kill()
        caller.wait()


def _check_until(backend, serial_values):
    drawn, reported = [], {}

    def jobs():  # endless; every job after the fifth would run 30 s
        for seed in itertools.count():
            drawn.append(seed)
            yield Job(seed, sleep_s=0.1 if seed < 5 else 30.0)

    met_at = []

    def met() -> bool:  # the first five results, in job order, are in
        if all(i in reported for i in range(5)):
            met_at.append(time.monotonic())
        return bool(met_at)

    results = run_jobs(compute, jobs(), backend, on_result=reported.__setitem__, until=met)
    assert time.monotonic() - met_at[0] < 15  # the 30 s jobs were stopped, not waited for
    assert [value for value, _ in results[:5]] == serial_values[:5]  # exactly, in job order
    assert len(results) == len(drawn) and all(r is None for r in results[5:])  # the rest dropped unreported
    assert sorted(reported) == list(range(5))
    # serially exactly the five; with two workers at most a job each and one queued beyond (local),
    # or two queued per actor (Ray)
    assert len(drawn) == 5 if backend is SERIAL else 5 < len(drawn) <= 5 + (4 if backend is RAY else 3)


@pytest.mark.parametrize("backend", [SERIAL, LOCAL], ids=["serial", "local"])
def test_until_draws_an_endless_generator_only_as_far_as_the_budget(backend, serial_values):
    _check_until(backend, serial_values)  # (on Ray: in the test below, on its running instance)
    assert multiprocessing.active_children() == []


def test_until_is_asked_before_each_job_is_drawn():
    seen = []

    def jobs():
        for seed in range(3):
            seen.append(seed)
            yield Job(seed)

    assert len(run_jobs(compute, jobs(), SERIAL, until=lambda: len(seen) >= 2)) == 2
    assert seen == [0, 1]


def test_in_order_hands_on_results_in_job_order_until_the_budget_is_met(tmp_path, serial_values):
    drawn, completed, kept = [], [], []

    def jobs():  # endless; job 0 finishes after jobs 1-3, and every job after the fifth would run 30 s
        for seed in itertools.count():
            drawn.append(seed)
            yield Job(seed, sleep_s=0.1 if seed < 6 else 30.0, mark=str(tmp_path / str(seed)),
                      wait_for=str(tmp_path / "3") if seed == 0 else "")

    start = time.monotonic()
    results = run_jobs(compute, jobs(), LOCAL, on_result=lambda i, r: completed.append(i),
                       in_order=lambda job, r: kept.append((job, r[0])), until=lambda: len(kept) >= 3)
    assert time.monotonic() - start < 25  # the 30 s jobs were stopped, not waited for
    assert results == []  # the ordered mode keeps nothing
    assert completed.index(1) < completed.index(0)  # job 0 came back after the ones behind it ...
    assert [job.seed for job, _ in kept] == [0, 1, 2]  # ... and was handed on first; job 3 (finished) never
    assert [value for _, value in kept] == serial_values[:3]
    assert len(drawn) <= 9  # the jobs held up behind job 0 and one per worker more (two of them slow)
    assert multiprocessing.active_children() == []


def test_in_order_on_one_process_draws_exactly_the_jobs_the_budget_keeps():
    drawn, kept = [], []

    def jobs():
        for seed in itertools.count():
            drawn.append(seed)
            yield Job(seed)

    assert run_jobs(compute, jobs(), SERIAL, in_order=lambda job, r: kept.append(job.seed),
                    until=lambda: len(kept) >= 3) == []
    assert kept == drawn == [0, 1, 2]
    assert run_jobs(compute, jobs(), SERIAL, in_order=kept.append, until=lambda: True) == []  # met already
    assert drawn == [0, 1, 2]  # nothing drawn


@pytest.mark.parametrize("kwargs, field", [
    ({"kind": "cluster"}, "kind='cluster'"),
    ({"workers": -1}, "workers=-1"),
    ({"threads_per_worker": 0}, "threads_per_worker=0"),
    ({"kind": "local", "ray_address": "auto"}, "ray_address='auto'"),
    ({"kind": "ray", "ray_address": "ray://nohost"}, "--ray ray://nohost"),
])
def test_backend_validation_names_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=f"^{field}: "):
        Backend(**kwargs)


def test_no_jobs_starts_nothing():
    assert run_jobs(compute, [], Backend(kind="ray", ray_address="127.0.0.1:1")) == []


def test_missing_ray_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ConfigError, match=r"^--ray local: Ray is not installed; pip install 'crowdpilot\[ray\]'$"):
        run_jobs(compute, JOBS, RAY)


def test_ray_matches_serial_and_shuts_down_what_it_started(serial_values):
    ray = pytest.importorskip("ray")
    assert not ray.is_initialized()
    calls = []
    results = run_jobs(compute, JOBS, RAY, on_result=lambda i, r: calls.append((i, r)))
    assert not ray.is_initialized()
    assert os.getpid() not in {pid for _, (pid, _) in results}
    _check(results, calls, serial_values, 2)


def test_ray_errors_an_unreachable_address_and_until(serial_values):
    ray = pytest.importorskip("ray")
    with pytest.raises(ConfigError, match=r"^--ray 127\.0\.0\.1:1: no Ray cluster reachable there"):
        run_jobs(compute, JOBS, Backend(kind="ray", ray_address="127.0.0.1:1"))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:  # an instance already running is used and left running
        with pytest.raises(RuntimeError, match=r"^rollout job 1 \(Job\(seed=1, .*\)\) failed: .*bad seed 1"):
            run_jobs(compute, [Job(0), Job(1, fail="runtime")], RAY)
        with pytest.raises(ConfigError) as info:
            run_jobs(compute, [Job(0), Job(1, fail="config")], RAY)
        assert type(info.value) is ConfigError and str(info.value) == "seed=1: rejected"
        with pytest.raises(ConfigError, match=r"^workers=3: the Ray cluster at local has 2 CPUs"):
            run_jobs(compute, JOBS, Backend(kind="ray", ray_address="local", workers=3))
        _check_until(RAY, serial_values)  # the actors still running a job killed
        assert ray.is_initialized()
    finally:
        ray.shutdown()
