"""The ``crowdpilot`` command line: wiring only; the work lives in the packages it calls."""

from __future__ import annotations

import functools
import math
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from crowdpilot import seeds
from crowdpilot.errors import ConfigError, CrowdpilotError, ExpertStopped, StoreError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Teach a small robot car to drive among pedestrians by imitation.")
console = Console(width=None if sys.stdout.isatty() else 160)
err = Console(stderr=True)

METRIC_ROWS = (("outcome", "{}"), ("time_s", "{:.1f}"), ("path_length_m", "{:.2f}"),
               ("mean_speed_mps", "{:.2f}"), ("min_surface_distance_m", "{:.2f}"), ("intimate_fraction", "{:.3f}"),
               ("personal_fraction", "{:.3f}"), ("mean_lateral_deviation_m", "{:.3f}"),
               ("mean_abs_jerk_mps3", "{:.2f}"), ("max_abs_jerk_mps3", "{:.2f}"))


# options several commands share: one name and help each. An option whose default is None takes
# the experiment's (crowdpilot.experiment.ExperimentConfig, what `crowdpilot demo` runs): one set of defaults
Workers = Annotated[int, typer.Option(help="rollout processes (0: one per core)")]
Ray = Annotated[str | None, typer.Option(help="run rollouts on this Ray cluster (address, 'auto' or 'local')")]
Pedestrians = Annotated[int | None, typer.Option(help="background pedestrians, 0..20 (default: the experiment's)")]
Width = Annotated[int | None, typer.Option(help="camera image width, pixels (default: the experiment's)")]
Height = Annotated[int | None, typer.Option(help="camera image height, pixels (default: the experiment's)")]


@functools.cache
def _defaults() -> Any:
    """The experiment's configuration, the defaults of the options left out (imported only then:
    it brings torch)."""
    from crowdpilot.experiment import ExperimentConfig

    return ExperimentConfig()


# the last stage of the shipped campus stem (part segmentation), below the trunk pretrained on it
STEM_STAGE = "layer2"


def _or_default(value: Any, default: Callable[[Any], Any]) -> Any:
    """``value``, or ``default(the experiment's config)`` when the option was left out (None)."""
    return default(_defaults()) if value is None else value


def _progress(count: str | None = "{task.completed:.0f}/{task.total}", transient: bool = True,
              disable: bool = False) -> Progress:
    """A progress display on stderr: each task's description, bar, ``count`` (None: none) and time."""
    columns = [TextColumn("{task.description}"), BarColumn(), *([TextColumn(count)] if count else []),
               TimeElapsedColumn()]
    return Progress(*columns, console=err, transient=transient, disable=disable)


def _check_seed(seed: int) -> None:
    if seed < 0:
        raise CrowdpilotError(f"--seed {seed}: a seed is a non-negative integer")


def _check_finite(option: str, value: float) -> None:
    if not math.isfinite(value):
        raise CrowdpilotError(f"{option} {value}: expected a finite number")


def _world(pedestrians: int | None):
    """The world of a command's ``--pedestrians`` (None: the experiment's; a range error names the
    option, not the config field)."""
    from crowdpilot.sim.scenarios import MAX_BACKGROUND, ScenarioConfig
    from crowdpilot.sim.world import WorldConfig

    if pedestrians is None:
        return WorldConfig()  # the library's crowd, the experiment's too (ExperimentConfig.pedestrians)
    if not 0 <= pedestrians <= MAX_BACKGROUND:
        raise CrowdpilotError(f"--pedestrians {pedestrians}: within 0..{MAX_BACKGROUND}")
    return WorldConfig(scenario=ScenarioConfig(n_background=pedestrians))


def _names(option: str, value: str) -> list[str]:
    """The comma-separated names of an option; at least one."""
    names = [n.strip() for n in value.split(",") if n.strip()]
    if not names:
        raise CrowdpilotError(f"{option} {value!r}: name at least one")
    return names


def _metrics_table(rows: list[tuple[str, dict]]) -> Table:
    table = Table(show_header=True, header_style="bold")
    table.add_column("metric")
    for name, _ in rows:
        table.add_column(name)
    for key, fmt in METRIC_ROWS:
        table.add_row(key, *(fmt.format(m[key]) if m.get(key) is not None else "-" for _, m in rows))
    table.add_row("detail", *(m["detail"] for _, m in rows))
    return table


def _run_sim(scenario: str, region: str, seed: int, out: Path | None, pedestrians: int | None, width: int | None,
             height: int | None, cameras: bool) -> dict:
    from crowdpilot.expert import ScriptedExpert
    from crowdpilot.expert.rollout import expert_episode
    from crowdpilot.sim.env import CampusEnv
    from crowdpilot.sim.scene import CameraRig

    world = _world(pedestrians)
    rig = CameraRig(**{k: v for k, v in (("width", width), ("height", height)) if v is not None})
    env = CampusEnv(scenario=scenario, region=region, render_cameras=cameras, camera=rig, world=world)
    expert = ScriptedExpert.of(world)
    writer = composer = None
    if out is not None:
        from crowdpilot.data.video import Mp4Writer
        from crowdpilot.sim.video import FrameComposer

        if out.suffix.lower() != ".mp4":
            raise CrowdpilotError(f"--out {out}: the video must be an .mp4 file")
        writer, composer = Mp4Writer(out), FrameComposer()
    try:
        with _progress("{task.completed:.0f} steps") as progress:
            task = progress.add_task(f"{scenario} in {region}, seed {seed}", total=None)

            def on_frame(obs: dict, info: dict, action, executed) -> None:
                progress.advance(task)
                if writer is not None:
                    views = {k: obs[k] for k in ("left", "center", "right")} if cameras else None
                    writer.write(composer.compose(env.world, views))

            info = expert_episode(env, expert, seed, on_frame)
    finally:
        if writer is not None:
            writer.close()
        env.close()
    return info["metrics"]


@app.command()
def sim(
    scenario: str = typer.Option("mixed", help="path_following, confronting, pedestrian_following, crossing or mixed"),
    region: str = typer.Option("train-1", help="a region name (see `crowdpilot regions`), or train / test"),
    seed: int = typer.Option(0, help="episode seed: fixes the layout, the people and their timing"),
    out: Path = typer.Option(None, help="write an MP4 of the episode here"),
    pedestrians: Pedestrians = None,
    width: int = typer.Option(None, help="camera image width, pixels (default: CameraRig's, for viewing)"),
    height: int = typer.Option(None, help="camera image height, pixels (default: CameraRig's)"),
    cameras: bool = typer.Option(True, help="render the three cameras (off: state only, map-only video)"),
) -> None:
    """The expert drives one episode; prints its metrics and optionally writes a video."""
    _check_seed(seed)
    metrics = _run_sim(scenario, region, seed, out, pedestrians, width, height, cameras)
    console.print(_metrics_table([(f"{scenario} / {region} / seed {seed}", metrics)]))
    if out is not None:
        console.print(f"video written to {out}")


@app.command()
def regions() -> None:
    """List the campus regions: name, split and description."""
    from crowdpilot.sim.regions import all_regions

    table = Table("region", "split", "surface", "description")
    for name, r in sorted(all_regions().items()):
        table.add_row(name, r.split, r.layout.surface, r.description)
    console.print(table)


@app.command()
def tour(out: Path = typer.Option(Path("crowdpilot-tour"), help="folder for the videos"),
         region: str = typer.Option("test-1", help="region to drive in"),
         seed: int = typer.Option(0, help="episode seed")) -> None:
    """The expert drives one episode of each encounter type and of a mixed route, with videos."""
    from crowdpilot.sim.scenarios import Scenario

    _check_seed(seed)
    rows = []
    for scenario in Scenario:
        path = out / f"{scenario.value}.mp4"
        rows.append((scenario.value, _run_sim(scenario.value, region, seed, path, None, None, None, True)))
    console.print(_metrics_table(rows))
    console.print(f"videos written to {out}/")


@app.command()
def collect(
    out: Path = typer.Option(..., help="episode store folder (created if new, appended to if not)"),
    episodes: int = typer.Option(None, help="episodes to record (default: the experiment's)"),
    scenarios: str = typer.Option(None, help="comma-separated scenarios, cycled through (default: the experiment's)"),
    regions: str = typer.Option(None, help="comma-separated regions or a split (default: the experiment's)"),
    seed: int = typer.Option(seeds.DEMONSTRATIONS, help="seed of the first episode; episode k uses seed + k"),
    pedestrians: Pedestrians = None,
    width: Width = None,
    height: Height = None,
    workers: Workers = 0,
    ray: Ray = None,
    noise_rate: float = typer.Option(0.0, help="steering impulses per second injected while the expert "
                                                "drives (labels stay the expert's; 0: none)"),
) -> None:
    """The expert drives and the store fills: demonstrations for behaviour cloning (Algorithm 1)."""
    from crowdpilot.data.collect import MAX_EPISODES, collect_expert
    from crowdpilot.data.store import EpisodeStore
    from crowdpilot.expert.noise import SteeringNoise
    from crowdpilot.sim.env import resolve_regions
    from crowdpilot.sim.scenarios import Scenario
    from crowdpilot.sim.scene import CameraRig

    if episodes is not None and not 1 <= episodes <= MAX_EPISODES:
        raise CrowdpilotError(f"--episodes {episodes}: within 1..{MAX_EPISODES:,}")
    _check_seed(seed)
    _check_finite("--noise-rate", noise_rate)
    noise = SteeringNoise(rate_per_s=noise_rate)
    scenario_names = _names("--scenarios", scenarios) if scenarios is not None else None
    region_names = _names("--regions", regions) if regions is not None else None
    chosen = [Scenario.parse(n) for n in _or_default(scenario_names, lambda d: d.demo_scenarios)]
    region_list = resolve_regions(list(_or_default(region_names, lambda d: d.demo_regions)))
    world = _world(pedestrians)
    episodes = _or_default(episodes, lambda d: d.demo_episodes)
    rig = CameraRig(width=_or_default(width, lambda d: d.policy.image_width),
                    height=_or_default(height, lambda d: d.policy.image_height))
    made = not out.exists()
    store = EpisodeStore.create(out, rig.width, rig.height)
    try:
        with _progress("{task.completed:.0f} frames") as progress:
            task = progress.add_task(f"recording {episodes} expert episodes", total=None)
            ids = collect_expert(store, chosen, region_list, episodes, seed, world, rig,
                                 on_frame=lambda: progress.advance(task), backend=_backend(workers, ray), noise=noise)
    except BaseException:
        if made:
            _remove_if_empty(store)  # a collection that failed at once leaves no empty store behind
        raise
    console.print(f"{len(ids)} new episodes ({episodes - len(ids)} already there) in {out}")


def _remove_if_empty(store) -> None:
    """Delete a store this command made if it holds nothing but its empty skeleton, and no other
    collection holds it (one that started beside this one, into the same new folder)."""
    import shutil

    from crowdpilot.data.store import SKELETON

    try:
        with store.collection("removing the empty store a failed collection made"):
            if store.episode_ids() or any(store.episodes_dir.iterdir()):
                return
            if {p.name for p in store.root.iterdir()} <= SKELETON:
                shutil.rmtree(store.root, ignore_errors=True)
    except StoreError:
        return  # another collection writes to it: not ours to remove


data_app = typer.Typer(no_args_is_help=True, help="Inspect, tidy, import and export episode stores.")
app.add_typer(data_app, name="data")


@data_app.command("info")
def data_info(path: Path = typer.Argument(..., help="episode store folder"),
              skip_corrupt: bool = typer.Option(False, help="list corrupt episodes and count the rest")) -> None:
    """Episodes and frames per sub-task, per source and per iteration."""
    from crowdpilot.data.store import EpisodeStore, summarize

    store = EpisodeStore.open(path)
    info = summarize(store, skip_corrupt=skip_corrupt)
    console.print(f"{path}: format_version {info['format_version']}, {info['episodes']} episodes, "
                  f"{info['frames']} frames ({info['duration_s'] / 60:.1f} min at {store.info['fps']} Hz), "
                  f"{store.info['width']}x{store.info['height']} x {len(store.info['cameras'])} cameras"
                  + (f" ({info['centre_only']} episodes of the centre view only)" if info["centre_only"] else "")
                  + f", version {info['fingerprint']}")
    table = Table("sub-task (mu*)", "episodes", "frames")
    for name, c in info["per_subtask"].items():
        table.add_row(name, str(c["episodes"]), str(c["frames"]))
    console.print(table)
    table = Table("source", "frames")
    for name, n in info["per_source"].items():
        table.add_row(name + (" (takeover frames)" if name == "intervention" else " driving"), str(n))
    console.print(table)
    table = Table("iteration", "episodes", "frames")
    for it, c in info["per_iteration"].items():
        table.add_row(str(it), str(c["episodes"]), str(c["frames"]))
    console.print(table)
    table = Table("episode source (method)", "iteration", "episodes", "frames")
    for row in info["per_source_iteration"]:
        table.add_row(row["source"], str(row["iteration"]), str(row["episodes"]), str(row["frames"]))
    console.print(table)
    for line in info["corrupt"]:
        console.print(f"skipped: {line}", markup=False, highlight=False)
    if info["unfinished"]:
        console.print(f"{len(info['unfinished'])} unfinished episode(s) left by stopped writers "
                      f"(never read; `crowdpilot data clean {path}` removes them)")


@data_app.command("export")
def data_export(
    path: Path = typer.Argument(..., help="episode store folder"),
    out: Path = typer.Argument(..., help="the dataset folder to write (must not exist)"),
    format: str = typer.Option("lerobot", "--format", help="lerobot: a LeRobotDataset v3.0"),
    fps: int = typer.Option(None, help="the dataset's frame rate; must be the store's (frames are not resampled)"),
) -> None:
    """Write the store as a dataset of another format (LeRobotDataset v3.0), nothing written half."""
    from crowdpilot.data.lerobot import export_lerobot
    from crowdpilot.data.store import EpisodeStore

    if format != "lerobot":
        raise CrowdpilotError(f"--format {format!r}: 'lerobot' (LeRobotDataset v3.0)")
    store = EpisodeStore.open(path)
    with _progress() as progress:
        task = progress.add_task(f"exporting {path}", total=len(store.episode_ids()))
        summary = export_lerobot(store, out, fps, on_episode=lambda done, n: progress.update(task, completed=done))
    console.print(f"{summary.episodes} episodes, {summary.frames} frames as a LeRobotDataset v3.0 in {summary.root}")


@data_app.command("import")
def data_import(
    tub: Path = typer.Argument(..., help="a Donkeycar tub folder (manifest.json, catalog_*.catalog, images/)"),
    path: Path = typer.Argument(..., help="episode store folder (created if new, appended to if not)"),
    format: str = typer.Option("donkeycar", "--format", help="donkeycar: a Donkeycar tub v2"),
    subtask: str = typer.Option(..., help="the sub-task mu* of every frame: path_following, confronting, "
                                "pedestrian_following or crossing"),
    calibration: Path = typer.Option(None, help="a car config (TOML, as for the robot): its max_steer_deg is the "
                                     "steering at angle +-1, its max_speed_mps the speed at throttle 1"),
    steer_deg_per_unit: float = typer.Option(None, help="degrees of steering at angle +-1 (default 50, or the "
                                             "calibration's)"),
    max_speed_mps: float = typer.Option(None, help="m/s at throttle 1 (default 1.5, or the calibration's)"),
    max_gap_s: float = typer.Option(0.3, help="records further apart than this (s) start a new episode"),
    label_pilot_frames: bool = typer.Option(False, help="the person's values are the training target of the "
                                            "pilot's frames too (off: the pilot's frames teach only mu*)"),
    width: int = typer.Option(None, help="a new store's image width (default: the tub's); images are resized"),
    height: int = typer.Option(None, help="a new store's image height (default: the tub's)"),
    fps: int = typer.Option(None, help="a new store's frame rate, Hz (default 10): the records nearest its ticks "
                            "are kept"),
) -> None:
    """Import recordings of another format (a Donkeycar tub) as episodes; all of them or none."""
    import dataclasses

    from crowdpilot.data.donkeycar import TubCalibration, import_tub, read_tub, tub_image_size
    from crowdpilot.data.store import EpisodeStore
    from crowdpilot.errors import UnknownNameError
    from crowdpilot.labels import SubTask
    from crowdpilot.robot.calibration import load_car_config

    if format != "donkeycar":
        raise CrowdpilotError(f"--format {format!r}: 'donkeycar' (a Donkeycar tub v2)")
    tasks = {t.slug: t for t in SubTask}
    if subtask not in tasks:
        raise UnknownNameError(f"--subtask {subtask!r}: one of {', '.join(tasks)}")
    cal = TubCalibration.from_car(load_car_config(calibration)) if calibration else TubCalibration()
    overrides = {"steer_deg_per_unit": steer_deg_per_unit, "max_speed_mps": max_speed_mps}
    cal = dataclasses.replace(cal, **{k: v for k, v in overrides.items() if v is not None})
    for option, value in (("--width", width), ("--height", height), ("--fps", fps)):
        if value is not None and value <= 0:
            raise CrowdpilotError(f"{option} {value}: a positive integer")
    records = read_tub(tub)  # a bad tub is one line, before any store is made
    made = not (path / "store.json").exists()
    if made:
        w, h = tub_image_size(records)
        store = EpisodeStore.create(path, width or w, height or h, fps=fps or 10)
    else:
        store = EpisodeStore.open(path)
        for option, value in (("--width", width), ("--height", height), ("--fps", fps)):
            key = option[2:]
            if value is not None and value != store.info[key]:
                raise CrowdpilotError(f"{option} {value}: {path} holds {key} {store.info[key]} (an existing store "
                                      "keeps its size and rate)")
    try:
        # no bar where nobody watches: rich's would leave a blank line before an error
        with _progress(disable=not err.is_terminal) as progress:
            task = progress.add_task(f"importing {tub}", total=None)
            summary = import_tub(store, records, tasks[subtask], cal, max_gap_s, label_pilot_frames,
                                 on_frame=lambda done, n: progress.update(task, completed=done, total=n))
    except BaseException:
        if made:
            _remove_if_empty(store)
        raise
    if summary.already_imported:
        console.print(f"{tub}: already imported into {path} as {summary.episode_ids[0]}..{summary.episode_ids[-1]} "
                      f"({summary.frames} frames); nothing new")
        return
    resized = (f"; images resized from {summary.resized_from[0]}x{summary.resized_from[1]} to "
               f"{store.info['width']}x{store.info['height']}" if summary.resized_from else "")
    console.print(f"{len(summary.episode_ids)} episodes ({summary.episode_ids[0]}..{summary.episode_ids[-1]}), "
                  f"{summary.frames} frames at {store.info['fps']} Hz from {summary.records} records "
                  f"(~{summary.tub_rate_hz:.0f} Hz; {summary.deleted} deleted records skipped); "
                  f"{summary.learner_frames} pilot frames, {summary.interventions} takeover(s); centre view only"
                  f"{resized}; in {path}", markup=False, highlight=False)


@data_app.command("clean")
def data_clean(path: Path = typer.Argument(..., help="episode store folder")) -> None:
    """Remove the unfinished episodes that stopped writers left behind."""
    from crowdpilot.data.store import EpisodeStore

    n = EpisodeStore.open(path).remove_unfinished()
    console.print(f"removed {n} unfinished episode(s) from {path}")


@app.command()
def train(
    data: Path = typer.Argument(..., help="episode store to learn from"),
    out: Path = typer.Option(..., help="checkpoint to write (its per-epoch log goes to OUT.csv)"),
    epochs: int = typer.Option(None, help="passes over the samples (default: the experiment's bc.epochs)"),
    samples_per_epoch: int = typer.Option(None, help="samples drawn per epoch, 0: all (default: the experiment's)"),
    backbone: str = typer.Option(None, help="any torchvision classification model by name (default: the "
                                 "experiment's, resnet18)"),
    weights: str = typer.Option(None, help="'campus' (the stem pretrained on the campus, shipped; the experiment's), "
                                "'imagenet' (torchvision's weights API), a .pth file, or 'none' (scratch)"),
    freeze_until: str = typer.Option(None, help="last frozen stage (its outputs are cached), or 'none' (default: "
                                     "the experiment's)"),
    motion_gap: int = typer.Option(None, help="steps (0.1 s) back to an earlier image the policy also sees; 0: none"),
    crop_top: int = typer.Option(None, help="image rows cropped off the top (sky); default: a sixth of the height"),
    side_cameras: bool = typer.Option(None, help="three-camera recovery samples (default: the experiment's, on)"),
    flip: bool = typer.Option(None, help="mirrored samples (default: the experiment's, on)"),
    photometric: float = typer.Option(None, help="per-sample lighting change, 0: none (default: the experiment's)"),
    one_hot: bool = typer.Option(False, help="one-hot action targets instead of the soft ones"),
    seed: int = typer.Option(0, help="training seed"),
) -> None:
    """Hierarchical behaviour cloning (Algorithm 1): the meta-controller and the four sub-task policies,
    with the experiment's network, augmentation and training settings unless told otherwise.
    Under ``torchrun --nproc-per-node N`` every batch is shared by N processes (DistributedDataParallel;
    gloo on CPUs, NCCL on GPUs) and the first writes the checkpoint and the logs."""
    import dataclasses

    from crowdpilot.data.store import EpisodeStore
    from crowdpilot.learning.bc import epoch_batches, init_process_group_from_env, new_policy, train_bc
    from crowdpilot.learning.dataset import cache_samples
    from crowdpilot.policy.checkpoint import check_output_file

    _check_seed(seed)
    rank, size = init_process_group_from_env()
    check_output_file(out)  # the checkpoint and its log: refused now, not after an epoch
    check_output_file(out.with_suffix(out.suffix + ".csv"), flag="--out log")
    store = EpisodeStore.open(data)
    episodes = store.episode_ids()
    if not episodes:
        raise CrowdpilotError(f"{data}: holds no episodes; record some with `crowdpilot collect`")
    exp = _defaults()
    height = store.info["height"]
    policy_cfg = dataclasses.replace(exp.policy, image_height=height, image_width=store.info["width"],
                                     crop_top=height // 6 if crop_top is None else crop_top, **_given(
                                         backbone=backbone, freeze_until=freeze_until, motion_gap=motion_gap))
    if weights is not None:
        policy_cfg = dataclasses.replace(policy_cfg, weights=None if weights == "none" else weights)
    train_cfg = dataclasses.replace(exp.bc, seed=seed, one_hot=one_hot,
                                    **_given(epochs=epochs, samples_per_epoch=samples_per_epoch))
    augment = dataclasses.replace(exp.augment, **_given(side_cameras=side_cameras, flip=flip, photometric=photometric))
    model = new_policy(policy_cfg, seed)
    with _progress("{task.completed:.0f}/{task.total:.0f}", disable=rank != 0) as progress:
        task = progress.add_task("verifying the episodes (SHA-256)", total=len(episodes))
        store.verify_episodes(episodes, on_episode=lambda: progress.advance(task))
        if policy_cfg.weights is None and rank == 0:  # after the checks, so a refusal is the only line
            progress.console.print(f"no pretrained weights: {policy_cfg.backbone} trains from scratch (pass "
                                   "--weights campus, imagenet or a file)")
        task = progress.add_task("decoding and augmenting", total=len(episodes))
        samples = cache_samples(store, episodes, model, augment, seed=seed, lazy=True,
                                on_episode=lambda: progress.advance(task))
        steps = epoch_batches(train_cfg, len(samples))
        task = progress.add_task(f"training on {len(samples)} samples", total=steps * train_cfg.epochs)
        rows = train_bc(model, samples, out, train_cfg, store.fingerprint(episodes),
                        on_batch=lambda e, b: progress.update(task, completed=e * steps + b + 1))
    if rank != 0:
        return
    table = Table(*(k for k in rows[0]))
    for r in rows:
        table.add_row(*(f"{v:.3f}" if isinstance(v, float) else str(v) for v in r.values()))
    console.print(table)
    console.print(f"checkpoint written to {out}; per-epoch log in {out}.csv; "
                  f"{len(samples)} samples from {len(episodes)} episodes ({dataclasses.asdict(augment)})"
                  + (f"; {size} processes" if size > 1 else ""))


def _given(**options: Any) -> dict[str, Any]:
    """The options given on the command line (those left out, None, keep the experiment's value)."""
    return {k: v for k, v in options.items() if v is not None}


@app.command()
def dagger(
    data: Path = typer.Argument(..., help="episode store with the demonstrations; new episodes are added to it"),
    init: Path = typer.Option(..., help="behaviour-cloning checkpoint (policy 0)"),
    out: Path = typer.Option(..., help="run folder: policy-000.pt .. policy-NNN.pt and iterations.json"),
    iterations: int = typer.Option(None, help="learn-from-intervention iterations (default: the experiment's)"),
    episodes: int = typer.Option(None, help="learner episodes per iteration, whole (given alone, it sets "
                                 "--seconds 0)"),
    seconds: float = typer.Option(None, help="drive this long per iteration (s; 0: --episodes whole episodes; "
                                  "default: the experiment's)"),
    backtrack_length: int = typer.Option(None, help="L: learner steps relabelled before an intervention"),
    weight: str = typer.Option(None, help="backtrack weight: linear, exponential or logarithmic"),
    takeover: str = typer.Option(None, help="restart: episode ends after the correction; return: hand back"),
    epochs: int = typer.Option(None, help="fine-tuning epochs per iteration (default: the experiment's)"),
    pedestrians: Pedestrians = None,
    method: str = typer.Option(None, help="lfi (Algorithm 2; the experiment's), or a baseline: dagger, hg_dagger, "
                               "sirius"),
    workers: Workers = 0,
    ray: Ray = None,
    expert: str = typer.Option("scripted", help="who watches and takes over: 'scripted' (the privileged expert) or "
                               "'keyboard' (you, at a keyboard or gamepad, in a window; the keyboard extra)"),
) -> None:
    """Hierarchical learn-from-intervention DAgger (Algorithm 2), or a baseline on the same loop; resumable.
    With ``--expert keyboard`` you are the expert: hold Space (a gamepad's button 4) to take over,
    arrows (sticks) to drive, hold 1-4 (buttons 0-3) to name the sub-task where the meta-controller
    is wrong, Escape to stop; the episodes run one at a time at the car's 10 Hz."""
    import dataclasses

    from crowdpilot.data.store import EpisodeStore
    from crowdpilot.learning.dagger import run_dagger
    from crowdpilot.learning.methods import get_method

    method = _or_default(method, lambda d: d.dagger.method)
    if method == "bc":
        raise CrowdpilotError("--method bc: behaviour cloning at equal labels needs LfI's budget; "
                              "run it with `crowdpilot baselines RUN`")
    world = _world(pedestrians)
    exp = _defaults()
    if episodes is not None and seconds is None:  # a number of episodes asked for, not the experiment's driving time
        seconds = 0.0
    train = dataclasses.replace(exp.dagger.train, **_given(epochs=epochs))
    cfg = dataclasses.replace(exp.dagger, method=method, train=train, **_given(
        iterations=iterations, episodes_per_iteration=episodes, seconds_per_iteration=seconds,
        backtrack_length=backtrack_length, weight=weight, takeover=takeover))
    if expert not in ("scripted", "keyboard"):
        raise CrowdpilotError(f"--expert {expert!r}: 'scripted' or 'keyboard'")
    if expert == "keyboard" and ray:
        raise CrowdpilotError("--expert keyboard: you drive here, one episode at a time (no --ray)")
    if expert == "keyboard" and get_method(method).privileged:
        raise CrowdpilotError(f"--method {method} --expert keyboard: {method} labels every step with the expert's "
                              "action, which a person does not give; use lfi, hg_dagger or sirius")
    store = EpisodeStore.open(data)
    person = None
    if expert == "keyboard":
        from crowdpilot.expert.keyboard import KeyboardConfig, KeyboardExpert

        person = KeyboardExpert(KeyboardConfig(max_steer_deg=world.car.max_steer_deg,
                                               max_speed_mps=world.car.max_speed_mps, fps=1.0 / world.car.dt_s))
    try:
        stats = run_dagger(store, init, out, cfg, world, exp.augment, backend=_backend(workers, ray), expert=person,
                           expert_name=expert if person else "",
                           log=lambda line: err.print(line, markup=False, highlight=False))
    except ExpertStopped as exc:
        console.print(f"{exc}; the episodes driven so far are in {data} (run the same command to go on)")
        return
    finally:
        if person is not None:
            person.close()
    table = Table("iteration", "episodes", "interventions", "added to D_h", "added to D_g (per sub-task)",
                  "expert-labelled frames")
    for row in stats:
        table.add_row(str(row["iteration"]), str(row["episodes"]), str(row["interventions"]), str(row["added_d_h"]),
                      ", ".join(f"{k} {v}" for k, v in row["added_d_g"].items()), str(row["expert_labelled_frames"]))
    console.print(table)
    console.print(f"checkpoints and iterations.json in {out}/")


@app.command("rollout")
def rollout_cmd(
    checkpoint: Path = typer.Argument(..., help="policy checkpoint"),
    episodes: int = typer.Option(5, help="episodes per scenario and split"),
    scenarios: str = typer.Option("path_following,confronting,pedestrian_following,crossing,mixed"),
    splits: str = typer.Option("train,test", help="region splits (or region names) to drive in"),
    pedestrians: Pedestrians = None,
) -> None:
    """A quick check of a checkpoint: the policy drives alone (nobody takes over) in training and test
    regions; success per scenario. A run's evaluation protocol is `crowdpilot evaluate RUN`."""
    from crowdpilot.evaluation.closed_loop import evaluate
    from crowdpilot.policy.checkpoint import load_checkpoint
    from crowdpilot.sim.env import resolve_regions
    from crowdpilot.sim.scenarios import Scenario

    if episodes < 1:
        raise CrowdpilotError(f"--episodes {episodes}: must be at least 1")
    chosen = [Scenario.parse(n) for n in _names("--scenarios", scenarios)]
    split_names = _names("--splits", splits)
    world = _world(pedestrians)
    model, _ = load_checkpoint(checkpoint)
    table = Table("split", "scenario", "success", "outcomes", "meta agreement")
    for split in split_names:
        regions = resolve_regions(split)
        with _progress(None) as progress:
            task = progress.add_task(f"driving in {split}", total=episodes * len(chosen))
            results = evaluate(model, chosen, regions, episodes, world=world,
                               on_episode=lambda *_, task=task: progress.advance(task))
        for name, r in results.items():
            table.add_row(split, name, f"{r['success']}/{r['episodes']}",
                          ", ".join(f"{k} {v}" for k, v in sorted(r["outcomes"].items())), f"{r['meta_agreement']:.2f}")
    console.print(table)


@app.command("eval", hidden=True)
def eval_cmd(
    checkpoint: Path = typer.Argument(..., help="policy checkpoint"),
    episodes: int = typer.Option(5, help="episodes per scenario and split"),
    scenarios: str = typer.Option("path_following,confronting,pedestrian_following,crossing,mixed"),
    splits: str = typer.Option("train,test", help="region splits (or region names) to drive in"),
    pedestrians: Pedestrians = None,
) -> None:
    """Deprecated name of `crowdpilot rollout`."""
    print("note: `crowdpilot eval` is now `crowdpilot rollout` (the old name goes in a later release)", file=sys.stderr)
    rollout_cmd(checkpoint, episodes, scenarios, splits, pedestrians)


@app.command()
def confusion(
    checkpoint: Path = typer.Argument(..., help="policy checkpoint"),
    store: Path = typer.Argument(..., help="episode store folder (a run's data/)"),
    threads: int = typer.Option(2, help="torch threads"),
) -> None:
    """The meta-controller on recorded frames: per sub-task mu*, how often it names it, by source,
    iteration and driver."""
    import torch

    from crowdpilot.data.store import EpisodeStore
    from crowdpilot.evaluation.offline import confusion_rows, meta_confusion
    from crowdpilot.labels import SubTask
    from crowdpilot.policy.checkpoint import load_checkpoint

    torch.set_num_threads(max(threads, 1))
    model, _ = load_checkpoint(checkpoint)
    episodes = EpisodeStore.open(store)
    with _progress(None) as progress:
        task = progress.add_task(f"{checkpoint.name} on {store}", total=len(episodes.episode_ids()))
        rows = confusion_rows(meta_confusion(model, episodes, on_episode=lambda: progress.advance(task)))
    table = Table("source", "iteration", "driver", "frames", *(g.slug for g in SubTask),
                  caption="k/n (m): named on k of the n frames where it was mu*, and on m frames in all")
    for r in rows:
        cells = [f"{r[g.slug]['recalled']}/{r[g.slug]['frames']} ({r[g.slug]['named']})" for g in SubTask]
        table.add_row(r["source"], str(r["iteration"]), r["driver"], str(r["frames"]), *cells)
    console.print(table)


@app.command()
def pretrain(
    out: Path = typer.Argument(..., help="weights file to write (.pth; its record goes to OUT.pth.json)"),
    trunk: bool = typer.Option(False, "--trunk", help="pretrain the stages above the stem on the episodes' "
                               "privileged targets (where the path and the people are), on the --stem weights; "
                               "without it, the stem on part segmentation"),
    stem: str = typer.Option(None, help="with --trunk: the stem's weights below the trunk (\"campus\", the "
                             "default: the shipped one, or a .pth file)"),
    episodes: int = typer.Option(None, help="expert episodes in the training regions (default: PretrainConfig's, "
                                 "with --trunk PerceptionConfig's)"),
    every: int = typer.Option(None, help="keep every n-th frame of an episode, its three cameras (default: the "
                              "config's)"),
    steps: int = typer.Option(None, help="optimiser steps (default: the config's)"),
    width: Width = None,
    height: Height = None,
    crop_top: int = typer.Option(None, help="rows cropped off the top, as the policy does (default: the "
                                 "experiment's)"),
    backbone: str = typer.Option(None, help="any torchvision classification model by name (default: the "
                                 "experiment's)"),
    freeze_until: str = typer.Option(STEM_STAGE, help="the stem's last stage: what part segmentation pretrains, "
                                     "and what the trunk (the stages above it) sits on with --trunk"),
    pedestrians: Pedestrians = None,
    seed: int = typer.Option(None, help="seed of the first episode; episode k uses seed + k (default: "
                             f"{seeds.PRETRAIN}, with --trunk {seeds.PERCEPTION})"),
    workers: Workers = 0,
    ray: Ray = None,
) -> None:
    """Pretrain the policy's backbone on the simulated campus (the stand-in for ImageNet weights):
    the stem on part segmentation, or with --trunk the stages above it on where the path and the
    people are; use the file as [policy] weights."""
    import dataclasses

    from crowdpilot.learning.pretrain import PretrainConfig, check_pretrainable, collect_parts, pretrain_stem
    from crowdpilot.policy.model import PolicyConfig
    from crowdpilot.sim.scene import CameraRig

    seed = (seeds.PERCEPTION if trunk else seeds.PRETRAIN) if seed is None else seed
    _check_seed(seed)
    if stem is not None and not trunk:
        raise ConfigError(f"--stem {stem}: only with --trunk (the stem the trunk is pretrained on)")
    stem = stem or "campus"
    given = _given(episodes=episodes, every=every, steps=steps)
    if trunk:
        from crowdpilot.learning.perception import PerceptionConfig

        base = PerceptionConfig()
    else:
        base = PretrainConfig()
    held_out = min(base.held_out, given.get("episodes", base.episodes) // 10)  # a tenth at most held out
    cfg = dataclasses.replace(base, seed=seed, held_out=held_out, **given)
    # the experiment's network, image size and crop by default
    policy = PolicyConfig(backbone=_or_default(backbone, lambda d: d.policy.backbone), freeze_until=freeze_until,
                          weights=stem if trunk else None,
                          image_height=_or_default(height, lambda d: d.policy.image_height),
                          image_width=_or_default(width, lambda d: d.policy.image_width),
                          crop_top=_or_default(crop_top, lambda d: d.policy.crop_top))
    check_pretrainable(policy)  # before minutes of driving
    world = _world(pedestrians)
    rig = CameraRig(width=policy.image_width, height=policy.image_height)
    with _progress("{task.completed:.0f}/{task.total:.0f}") as progress:
        if trunk:
            from crowdpilot.learning.perception import collect_scenes, pretrain_trunk, trunk_stage_names

            if not trunk_stage_names(policy):
                raise ConfigError(f"--freeze-until={freeze_until}: the backbone's last stage; --trunk needs "
                                  "stages above the stem")
            _check_stem(policy, stem)
            task = progress.add_task("expert episodes with privileged targets", total=cfg.episodes)
            data = collect_scenes(cfg, rig, world, _backend(workers, ray), on_episode=lambda: progress.advance(task))
            task = progress.add_task("pretraining the trunk", total=cfg.steps)
            record = pretrain_trunk(policy, data, cfg, out, world=world, rig=rig,
                                    on_step=lambda k, loss: progress.update(task, completed=k + 1))
        else:
            task = progress.add_task("expert episodes with part labels", total=cfg.episodes)
            data = collect_parts(cfg, rig, world, _backend(workers, ray), on_episode=lambda: progress.advance(task))
            task = progress.add_task("pretraining the stem", total=cfg.steps)
            record = pretrain_stem(policy, data, cfg, out,
                                   on_step=lambda k, loss: progress.update(task, completed=k + 1), world=world)
    if trunk:
        held = record["held_out"]
        sides = ", ".join(f"{k} m {v['right']:.2f}" for k, v in held.get("side_right", {}).items()
                          if v["right"] is not None) or "none held out"
        console.print(f"{record['train_samples']} samples, {cfg.steps} steps in {record['seconds']:.0f} s; loss "
                      f"{record['loss_first']:.3f} -> {record['loss_last']:.3f}; held-out side of the path right: "
                      f"{sides}")
        console.print(f"weights written to {out} (record in {out}.json); use them as \\[policy] weights = "
                      f"\"{out}\" with freeze_until = \"{record['stages']}\"")
        return
    iou = ", ".join(f"{k} {v:.2f}" for k, v in record["held_out_iou"].items() if v is not None) or "none held out"
    console.print(f"{record['train_frames']} frames, {cfg.steps} steps in {record['seconds']:.0f} s; loss "
                  f"{record['loss_first']:.3f} -> {record['loss_last']:.3f}; held-out IoU: {iou}")
    console.print(f"weights written to {out} (record in {out}.json); use them as \\[policy] weights = \"{out}\"")


def _check_stem(policy, stem: str) -> None:
    """ConfigError (one line, naming --stem) unless ``stem`` holds every tensor of ``policy``'s stem."""
    import torch

    from crowdpilot.policy.model import check_policy_config, stem_names

    try:
        check_policy_config(policy)
    except ConfigError as exc:
        raise ConfigError(f"--stem {stem}: {exc}") from None
    if stem == "campus":
        return
    try:
        state = torch.load(stem, map_location="cpu", weights_only=True)
    except Exception as exc:  # a file of anything else: pickle, zip or EOF errors
        raise ConfigError(f"--stem {stem}: not a state dict torch can load ({type(exc).__name__})") from None
    missing = [k for k in stem_names(policy).values() if not isinstance(state, dict) or k not in state]
    if missing:
        raise ConfigError(f"--stem {stem}: lacks {len(missing)} of the stem's tensors up to {policy.freeze_until} "
                          f"(first {missing[0]}); give the stem pretrained to --freeze-until")


@app.command("export")
def export_cmd(checkpoint: Path = typer.Argument(..., help="policy checkpoint"),
               out: Path = typer.Option(..., help="ONNX file to write")) -> None:
    """Write the policy as ONNX and check ONNX Runtime against PyTorch on a frame."""
    import numpy as np
    import torch

    from crowdpilot.policy.checkpoint import check_output_file, load_checkpoint
    from crowdpilot.policy.export import export_onnx, onnx_probabilities, onnx_session

    check_output_file(out, inputs=(checkpoint,))  # never the checkpoint itself, nor a folder
    model, _ = load_checkpoint(checkpoint)
    export_onnx(model, out)
    cfg = model.cfg
    frame = np.random.default_rng(0).integers(0, 256, (cfg.image_height, cfg.image_width, cfg.input_channels),
                                              dtype=np.uint8)
    with torch.no_grad():
        ref = [t.softmax(-1).numpy() for t in model(torch.from_numpy(frame)[None])]
    got = onnx_probabilities(onnx_session(out), frame)
    diff = max(float(np.abs(a - b).max()) for a, b in zip(ref, got, strict=True))
    console.print(f"ONNX model written to {out}; largest difference from PyTorch {diff:.2e}")


@app.command()
def drive(
    car: Path = typer.Option(..., help="the car config (TOML): calibration, [actuator], [cameras], [takeover]"),
    policy: Path = typer.Option(..., help="the policy: an ONNX export (the car's light install), or a checkpoint"),
    world: str = typer.Option("car", help="car: its cameras; sim: the simulator's cameras, the car's actuators"),
    out: Path = typer.Option(None, help="episode store to record into (created if missing; none: drive only)"),
    episodes: int = typer.Option(1, help="episodes to drive"),
    seconds: float = typer.Option(60.0, help="length of an episode (s; 0: until Ctrl-C, the e-stop or a trip)"),
    iteration: int = typer.Option(1, help="the DAgger iteration the episodes belong to (their key for dagger)"),
    takeover: str = typer.Option("return", help="return: the policy drives on after you hand back; restart: "
                                 "the episode ends"),
    backtrack_length: int = typer.Option(10, help="L: the policy's steps relabelled before a takeover"),
    scenario: str = typer.Option("mixed", help="--world sim: the scenario"),
    region: str = typer.Option("train", help="--world sim: a region, or train / test"),
    pedestrians: int = typer.Option(12, help="--world sim: background pedestrians, 0..20"),
    seed: int = typer.Option(0, help="added to the episodes' keys (as dagger's --seed)"),
) -> None:
    """Drive with a policy at 10 Hz; take over with the transmitter (mode switch or a stick), name
    the sub-task with 1-4 and Enter, stop with Enter alone or Ctrl-C. Neutral on every way out."""
    from crowdpilot.robot.config import load_robot_config
    from crowdpilot.robot.session import DriveOptions
    from crowdpilot.robot.session import drive as drive_car

    robot = load_robot_config(car)
    opts = DriveOptions(world=world, episodes=episodes, seconds=seconds, iteration=iteration, seed=seed,
                        takeover=takeover, backtrack_length=backtrack_length, scenario=scenario, region=region,
                        pedestrians=pedestrians)
    err.print(f"driving with {policy} through the {robot.actuator.driver} on {robot.actuator.port} "
              f"({'simulator' if world == 'sim' else 'cameras'}); Enter: e-stop, 1-4 Enter: name the sub-task",
              markup=False, highlight=False)
    summaries = drive_car(robot, policy, out, opts, log=lambda line: err.print(line, markup=False, highlight=False))
    written = [s["episode"] for s in summaries if "episode" in s]
    if out is not None:
        console.print(f"{len(written)} episodes written to {out}" + (f" ({', '.join(written)})" if written else ""))


car_app = typer.Typer(no_args_is_help=True, help="The real car: calibrate its channels, set up its Maestro.")
app.add_typer(car_app, name="car")


@car_app.command("calibrate")
def car_calibrate(
    out: Path = typer.Option(..., help="the car config to write (an existing one gives the defaults)"),
    bridge: str = typer.Option(None, help="the Arduino bridge's port: read the pulses off the receiver"),
    maestro: str = typer.Option(None, help="the Maestro's command port (written to [actuator]); pulses are typed"),
) -> None:
    """Walk through each channel's min, neutral and max pulses and the throttle cap; write the car config."""
    from crowdpilot.robot.calibrate import calibrate

    if bridge and maestro:
        raise CrowdpilotError("--bridge and --maestro: the car drives through one of them")
    if bridge:
        from crowdpilot.robot.bridge import Bridge
        from crowdpilot.robot.calibration import CarCalibration

        with Bridge.open(bridge, CarCalibration(), check_limits=False) as board:
            calibrate(out, sys.stdin, sys.stdout, board, bridge_port=bridge)
    else:
        calibrate(out, sys.stdin, sys.stdout, maestro_port=maestro or "")


@car_app.command("maestro")
def car_maestro(
    car: Path = typer.Option(..., help="the car config: its channels and neutral pulses"),
    write: bool = typer.Option(False, help="write the settings that differ over USB (else check and say)"),
    timeout_s: float = typer.Option(0.25, help="the serial timeout: a host silent this long sends the channels home"),
) -> None:
    """Check (or --write) the Maestro's USB settings that make a dead host mean neutral: USB Dual Port,
    a serial timeout, each channel's home at its neutral pulse."""
    from crowdpilot.robot.config import load_robot_config
    from crowdpilot.robot.maestro_usb import MaestroUsb, MaestroUsbError, differences, instructions, wanted
    from crowdpilot.robot.maestro_usb import write as write_settings

    cal = load_robot_config(car).calibration
    settings = wanted(cal, timeout_s)
    try:
        usb = MaestroUsb.find()
        if write:
            changed = write_settings(usb, settings)
            for s, had in changed:
                console.print(f"{s.name}: {s.say(had)} -> {s.say(s.value)}")
            console.print(f"{usb.name}: {'settings written and applied' if changed else 'already set'}")
            return
        wrong = differences(usb, settings)
    except MaestroUsbError as exc:
        err.print(f"error: {exc}\n{instructions(cal, timeout_s)}", markup=False, highlight=False)
        raise typer.Exit(2) from None
    for s, have in wrong:
        console.print(f"{s.name}: {s.say(have)}, the car needs {s.say(s.value)}")
    if wrong:
        console.print(f"run again with --write, or by hand:\n{instructions(cal, timeout_s)}", markup=False,
                      highlight=False)
        raise typer.Exit(1)
    console.print(f"{usb.name}: the serial timeout and home positions are set")


def _backend(workers: int, ray: str | None):
    from crowdpilot.drive.parallel import Backend

    if ray:
        return Backend(kind="ray", workers=workers, ray_address=ray)
    return Backend(kind="local", workers=workers)


class _StageProgress:
    """One progress bar per kind of work, fed by the experiment's (what, done, total) callback."""

    def __init__(self, progress: Progress):
        self.progress, self.tasks = progress, {}

    def __call__(self, what: str, done: int, total: int) -> None:
        if what not in self.tasks:
            self.tasks[what] = self.progress.add_task(what, total=total or None)
        self.progress.update(self.tasks[what], completed=done, total=total or None)


@contextmanager
def _stage_output(workers: int, ray: str | None) -> Iterator[tuple[Callable[[str], None], _StageProgress, Any]]:
    """What the experiment's stages report to and run on: a log and progress bars on stderr, and the backend asked."""
    with _progress(transient=False) as progress:
        log = lambda line: progress.console.print(line, markup=False, highlight=False)  # noqa: E731
        yield log, _StageProgress(progress), _backend(workers, ray)


def _experiment(run_dir: Path, config, stages, workers: int, ray: str | None):
    from crowdpilot.experiment import check_before_run, run_experiment

    check_before_run(run_dir, config, stages)  # a mistake is one line, before any progress is drawn
    with _stage_output(workers, ray) as (log, progress, backend):
        return run_experiment(run_dir, config, backend, log, progress, stages)


@app.command()
def demo(
    run_dir: Path = typer.Argument(Path("crowdpilot-run"), help="run folder (created, or resumed)"),
    config: str = typer.Option(None, help="a TOML file of overrides, or 'full' for the paper's size"),
    workers: Workers = 0,
    ray: Ray = None,
) -> None:
    """The paper's experiment: demonstrations, behaviour cloning, learn-from-intervention DAgger,
    evaluation on the test roads, and the report."""
    from crowdpilot.experiment import STAGES, growth_summary, load_config, success_summary

    run = _experiment(run_dir, load_config(config), STAGES, workers, ray)
    for line in growth_summary(run):
        console.print(line, markup=False, highlight=False)
    for policy, rate in success_summary(run).items():
        console.print(f"{policy}: {rate:.0%} successful attempts (confronting, crossing)")
    console.print(f"stages took {run.seconds:.0f} s in all; report: {run.root / 'report' / 'report.html'}")


@app.command("evaluate")
def evaluate_run(
    run_dir: Path = typer.Argument(..., help="a run folder made by `crowdpilot demo`"),
    roads: str = typer.Option("test", help="'test' (the protocol and the report) or 'validation' (the "
                              "training regions at a held-out layout, where settings are chosen)"),
    workers: Workers = 0,
    ray: Ray = None,
    oracle_subtask: bool = typer.Option(False, help="with --roads validation: a diagnostic where the head of "
                                        "mu* acts at every step, the sub-task policies alone (validation-oracle/)"),
    recorded_crowd: str = typer.Option(None, help="the test roads again with real people replayed beside the ORCA "
                                       "walkers: a shipped recording (students003, zara01) or a UCY-format file; the "
                                       "last policy and the expert drive (crowds/NAME/), the report compares"),
) -> None:
    """(Re)run the evaluation protocol of a run (finished attempts are reused) and rebuild its report;
    with ``--roads validation``, the protocol on the validation roads instead (``validation/``)."""
    from crowdpilot.experiment import Context, evaluate_crowd, open_run, validate

    if roads not in ("test", "validation"):
        raise CrowdpilotError(f"--roads {roads!r}: 'test' or 'validation'")
    if oracle_subtask and roads != "validation":
        raise CrowdpilotError("--oracle-subtask: a diagnostic of the validation roads only (add --roads validation)")
    if recorded_crowd is not None and (roads != "test" or oracle_subtask):
        raise CrowdpilotError("--recorded-crowd: the test roads only (without --roads validation or --oracle-subtask)")
    run = open_run(run_dir)
    if recorded_crowd is not None:
        with _stage_output(workers, ray) as output:
            evaluate_crowd(Context(run, *output), recorded_crowd)
        from crowdpilot.evaluation.report import build_report

        build_report(run_dir)
        console.print(f"crowds/ and the report in {run_dir}/")
        return
    if roads == "validation":
        if not run.done("dagger"):
            raise CrowdpilotError(f"{run_dir}: stage 'dagger' not finished; run `crowdpilot demo {run_dir}` first")
        with _stage_output(workers, ray) as output:
            validate(Context(run, *output), oracle_subtask)
        console.print(f"{'validation-oracle' if oracle_subtask else 'validation'}/evaluation.json in {run_dir}/")
        return
    run.reopen("evaluate")
    _experiment(run_dir, run.cfg, ("evaluate", "report"), workers, ray)
    console.print(f"evaluation.json and report in {run_dir}/")


@app.command()
def baselines(
    run_dir: Path = typer.Argument(..., help="a finished run folder made by `crowdpilot demo`"),
    methods: str = typer.Option("bc,dagger,hg_dagger,sirius", help="comma-separated methods to compare with LfI"),
    workers: Workers = 0,
    ray: Ray = None,
) -> None:
    """Run the baselines from the run's warm start at the same budget, evaluate them, rebuild the report."""
    from crowdpilot.experiment import open_run

    run = open_run(run_dir)
    for stage in ("dagger", "evaluate"):
        if not run.done(stage):
            raise CrowdpilotError(f"{run_dir}: stage {stage!r} not finished; run `crowdpilot demo {run_dir}` first")
    run.set_baselines(tuple(m.strip() for m in methods.split(",") if m.strip()))
    _experiment(run_dir, run.cfg, ("baselines", "report"), workers, ray)
    console.print(f"baselines.json and report in {run_dir}/")


@app.command()
def report(run_dir: Path = typer.Argument(..., help="a run folder")) -> None:
    """Write the run's HTML and Markdown report (figures, tables, clips)."""
    from crowdpilot.evaluation.report import build_report

    paths = build_report(run_dir)
    console.print(f"report written to {paths.html} and {paths.markdown}")


def main() -> None:
    try:
        app()
    except CrowdpilotError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except OSError as exc:  # a place the user named: read-only, not a folder, no permission, disk full...
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"error: {where}{exc.strerror or exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
