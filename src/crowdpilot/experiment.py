"""The paper's experiment end to end, as resumable stages of one run directory.

Stages, in order (each is skipped when ``run.json`` says it is done, so a rerun reuses finished
stages and an interrupted one resumes from its own keyed steps):

1. ``collect``: the expert drives ``demo_episodes`` episodes in the training regions (``data/``);
2. ``bc``: Algorithm 1 trains the warm start (``bc.pt``);
3. ``dagger``: Algorithm 2 iterates from it (``dagger/policy-00i.pt``, ``dagger/iterations.json``),
   and ``growth.json`` gets the dataset size per iteration per sub-task and every policy's
   meta-controller on the same frames (the run's learner frames, ``meta_mistakes``);
4. ``evaluate``: the protocol of :mod:`crowdpilot.evaluation.protocol` on the test roads for
   every policy (``evaluation.json``, ``attempts.jsonl``, ``clips/``) and for the scripted expert
   on the same attempts, the ceiling (``expert/``);
5. ``baselines`` (when ``baselines`` names methods): each runs the same iterations from the same
   warm start, behaviour cloning at LfI's expert-labelled frames, and is evaluated the same way
   (``baselines/<method>/``, ``baselines.json``);
6. ``report``: ``report/report.html`` and ``report/report.md``.

Layout of a run directory::

    RUN/run.json          format_version, the config, the world (simulator settings and regions as
                          loaded), library versions, stage timings
    RUN/data/             the episode store (demonstrations and every method's episodes)
    RUN/bc.pt  RUN/dagger/  RUN/baselines/  RUN/evaluation.json  RUN/expert/  RUN/growth.json  RUN/report/
    RUN/validation/       the protocol on the validation roads (:func:`validate`, on request)

The defaults are the demo's size (14-21 minutes on 2 cores); ``full.toml`` in this package is
the paper's size (5 iterations, 20 attempts on all four test roads).
"""

from __future__ import annotations

import dataclasses
import json
import time
import tomllib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

from crowdpilot import library_versions, seeds
from crowdpilot.config import first_difference, from_mapping, read_as_now, require, with_added, without_retired
from crowdpilot.data.files import standard_json
from crowdpilot.drive.parallel import Backend
from crowdpilot.errors import ConfigError, RunError
from crowdpilot.evaluation.protocol import EXPERT, SUCCESS_SCENARIOS, ProtocolConfig, evaluate_policies, success_table
from crowdpilot.expert.config import ExpertConfig
from crowdpilot.expert.noise import LateBypass, SteeringNoise
from crowdpilot.learning.augment import AugmentConfig
from crowdpilot.learning.bc import TrainConfig
from crowdpilot.learning.dagger_config import DaggerConfig
from crowdpilot.learning.methods import METHODS
from crowdpilot.policy.model import PolicyConfig
from crowdpilot.sim.scenarios import Scenario, ScenarioConfig
from crowdpilot.sim.world import WorldConfig

FORMAT_VERSION = 1
STAGES = ("collect", "bc", "dagger", "evaluate", "baselines", "report")
# the layout of the validation roads (the training regions held out): no demonstration or DAgger
# episode draws it (check_validation_roads), and it is not the test roads' either
VALIDATION_LAYOUT_SEED = seeds.VALIDATION_LAYOUT
# every policy's meta-controller runs on every second learner frame of the run (growth.json's
# meta_mistakes): all of them took 80 s at the demo's size (4 policies, 9,000 frames), half 40
META_EVERY = 2


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything a run depends on; saved in ``run.json`` and checked when a run is resumed."""

    # fields added since whose default differs from what runs made before them did (config.with_added)
    ADDED: ClassVar[dict[str, Any]] = {"demo_late_bypass": {"share": 0.0}}

    # 48 demonstrations: with 20 the meta-controller memorised them; 48 keeps the demo within 20 minutes
    demo_episodes: int = 48
    demo_regions: tuple[str, ...] = ("train",)
    demo_scenarios: tuple[str, ...] = tuple(s.value for s in Scenario)
    # steering impulses while the expert demonstrates (expert.noise; the labels stay the expert's)
    demo_noise: SteeringNoise = field(default_factory=SteeringNoise)
    # every demonstration's bypass of an oncoming walker driven late, from 5-9 m, labelled by the
    # nominal expert (expert.noise): the heads see the late swerve a learner needs
    demo_late_bypass: LateBypass = field(default_factory=lambda: LateBypass(share=1.0))
    pedestrians: int = ScenarioConfig().n_background  # background walkers per episode, 0..20
    # the scripted expert who plays the human: it demonstrates, labels, takes over in the iterations
    # and judges every protocol attempt (the run's world carries it)
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    seed: int = seeds.DEMONSTRATIONS  # the first demonstration's (episode k: seed + k)
    # 64x48 images on the shipped campus backbone (the simulator's stand-in for ImageNet weights: the
    # stem pretrained on part segmentation, the trunk above it on where the path and the people are),
    # all of it frozen so the heads train to convergence on its cached features; why, in
    # docs/experiments.md ("A frozen backbone that knows where the people are", "Why the defaults")
    policy: PolicyConfig = field(default_factory=lambda: PolicyConfig(
        weights="campus", freeze_until="layer4", image_height=48, image_width=64, crop_top=8))
    # per-sample lighting (off in the library): without it the warm start crept on unseen roads' empty starts
    augment: AugmentConfig = field(default_factory=lambda: AugmentConfig(photometric=0.3))
    # the heads on the frozen backbone's features: 20 passes over every sample (a pass takes seconds),
    # the meta-controller's logits corrected by its training prior (tau 1)
    bc: TrainConfig = field(default_factory=lambda: TrainConfig(epochs=20, samples_per_epoch=0, warmup_frac=0.05,
                                                                meta_prior_correction=1.0))
    # each iteration the learner drives 5 minutes of the encounters, then the last policy is
    # fine-tuned on everything so far (Algorithm 2's pi_i from pi_{i-1}) with its own samples at half
    # the loss, the meta-controller taught its agreements too; 5 passes over every sample, warm-up then
    # cosine from 3e-4
    dagger: DaggerConfig = field(default_factory=lambda: DaggerConfig(
        iterations=3, episodes_per_iteration=20, seconds_per_iteration=300.0,
        interactive_share=0.5, meta_agreements=1.0, action_share=0.5,
        scenarios=("confronting", "pedestrian_following", "crossing", "mixed"),
        train=TrainConfig(epochs=5, samples_per_epoch=0, lr=3e-4, warmup_frac=0.1, meta_prior_correction=1.0)))
    evaluation: ProtocolConfig = field(default_factory=lambda: ProtocolConfig(attempts=3))
    # the validation roads: the training regions with a layout no recorded episode has (checked,
    # :func:`check_validation_roads`); settings are chosen on them, never on the test roads
    # (`crowdpilot evaluate RUN --roads validation`, benchmarks/ablation.py)
    validation: ProtocolConfig = field(default_factory=lambda: ProtocolConfig(
        roads=("train",), attempts=6, scenarios=("confronting", "crossing"), seed=seeds.VALIDATION,
        layout_seed=VALIDATION_LAYOUT_SEED, clips_per_policy=0))
    baselines: tuple[str, ...] = ()  # methods to compare with LfI: bc, dagger, hg_dagger, sirius

    def __post_init__(self) -> None:
        from crowdpilot.data.collect import MAX_EPISODES

        require(1 <= self.demo_episodes <= MAX_EPISODES, "demo_episodes", self.demo_episodes,
                f"within 1..{MAX_EPISODES:,}")
        require(0 <= self.pedestrians <= 20, "pedestrians", self.pedestrians, "within 0..20")
        require(self.dagger.method == "lfi", "dagger.method", self.dagger.method,
                "the main run is LfI; name other methods in baselines")
        from crowdpilot.sim.env import resolve_regions
        from crowdpilot.sim.regions import get_region

        for name, regions, split in (("demo_regions", self.demo_regions, "train"),
                                     ("dagger.regions", self.dagger.regions, "train"),
                                     ("evaluation.roads", self.evaluation.roads, "test"),
                                     ("validation.roads", self.validation.roads, "train")):
            try:
                resolved = resolve_regions(list(regions))
            except ConfigError as exc:
                raise ConfigError(f"{name}: {exc}") from None
            for region in resolved:
                require(get_region(region).split == split, name, region,
                        f"a {split} region (the test roads are never used for data; the validation roads are "
                        "training regions at a held-out layout)")
        require(len(self.demo_scenarios) >= 1, "demo_scenarios", self.demo_scenarios, "name at least one scenario")
        for s in self.demo_scenarios:
            Scenario.parse(s)
        others = [k for k in METHODS if k != "lfi"]
        for m in self.baselines:
            require(m in others, "baselines", m, f"one of {', '.join(others)}")

    @property
    def world(self) -> WorldConfig:
        return WorldConfig(scenario=ScenarioConfig(n_background=self.pedestrians), expert=self.expert)

    def world_record(self) -> dict:
        """The simulator a run's episodes come from, as ``run.json`` keeps it: the world's settings
        (car, scenario rules, episode limits) and every region the run uses as loaded from its file
        (so an edited region file, or a library whose scenario rules changed, shows on resume)."""
        from crowdpilot.sim.env import resolve_regions
        from crowdpilot.sim.regions import get_region

        names = sorted({r for regions in (self.demo_regions, self.dagger.regions, self.evaluation.roads)
                        for r in resolve_regions(list(regions))})
        return _jsonable({"config": asdict(self.world), "regions": {n: asdict(get_region(n)) for n in names}})


def load_config(path: str | Path | None) -> ExperimentConfig:
    """The demo's defaults (``None``), the packaged ``full`` config, or a TOML file of overrides of
    the defaults (tables merge: ``[dagger.train] epochs = 2`` changes only that field)."""
    if path is None:
        return ExperimentConfig()
    if str(path) == "full":
        text, source = resources.files("crowdpilot").joinpath("full.toml").read_text(), "full.toml"
    else:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"--config {path}: no such file (or use --config full)")
        try:
            text, source = p.read_text(), str(p)
        except UnicodeDecodeError:
            raise ConfigError(f"{p}: not a UTF-8 text file, so not a TOML config") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML ({exc})") from None
    return from_mapping(ExperimentConfig, _merged(_jsonable(asdict(ExperimentConfig())), data), source=source)


def _merged(base: dict, overrides: dict) -> dict:
    """``overrides`` laid over the defaults table by table, so a file names only what it changes."""
    out = dict(base)
    for key, value in overrides.items():
        out[key] = _merged(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) else value
    return out


def _jsonable(obj: Any) -> Any:
    return json.loads(standard_json(obj, default=str))


class Run:
    """A run directory: its config and which stages are done (``run.json``)."""

    def __init__(self, root: str | Path, cfg: ExperimentConfig):
        self.root = Path(root)
        self.cfg = cfg
        self.path = self.root / "run.json"
        config = _jsonable(asdict(cfg))
        world = cfg.world_record()
        if self.path.exists():
            try:
                info = json.loads(self.path.read_text())
            except json.JSONDecodeError as exc:
                raise RunError(f"{self.path}: not valid JSON ({exc}); the run is damaged") from None
            if info.get("format_version") != FORMAT_VERSION:
                raise RunError(f"{self.path}: format_version={info.get('format_version')!r}, "
                               f"this crowdpilot reads {FORMAT_VERSION}")
            recorded = _with_defaults(info.get("config"), self.path)
            if recorded != config:
                key = first_difference(recorded, config)
                raise RunError(f"{self.path}: made with another configuration ({key}); "
                               f"pass the same --config or choose another run directory")
            if "world" not in info:
                raise RunError(f"{self.path}: has no 'world' entry (made by a crowdpilot that did not record its "
                               f"scenario rules and regions), so its episodes may come from another world; "
                               f"choose another run directory")
            recorded_world = _world_with_defaults(info["world"], self.path)
            if recorded_world != world:
                key = first_difference(recorded_world, world, "world")
                raise RunError(f"{self.path}: made in another world ({key}); a region file or the scenario "
                               f"rules changed since: restore them or choose another run directory")
            self.info = info
        else:
            if self.root.exists() and any(self.root.iterdir()):
                raise RunError(f"{self.root}: exists and is not a crowdpilot run (no run.json)")
            self.root.mkdir(parents=True, exist_ok=True)
            self.info = {"format_version": FORMAT_VERSION, "kind": "crowdpilot-run", "config": config,
                         "world": world, "versions": library_versions(), "stages": {}}
            self._save()

    def done(self, stage: str) -> bool:
        return bool(self.info["stages"].get(stage, {}).get("done"))

    def finish(self, stage: str, seconds: float, **extra: Any) -> None:
        self.info["stages"][stage] = {"done": True, "seconds": round(seconds, 1), **extra}
        self._save()

    def reopen(self, stage: str) -> None:
        """Mark ``stage`` as not done, so the next run of it goes again (reusing its keyed results)."""
        self.info["stages"].pop(stage, None)
        self._save()

    def set_baselines(self, methods: tuple[str, ...]) -> None:
        """Name the methods the run compares (the only config a finished run may change)."""
        self.cfg = dataclasses.replace(self.cfg, baselines=methods)  # validated here
        self.info["config"] = _jsonable(asdict(self.cfg))
        self.reopen("baselines")

    def _save(self) -> None:
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(standard_json(self.info, indent=1))
        tmp.replace(self.path)

    @property
    def seconds(self) -> float:
        return sum(s.get("seconds", 0.0) for s in self.info["stages"].values())


def _with_defaults(recorded: Any, path: Path) -> Any:
    """A run's recorded config with the fields added to crowdpilot since at their defaults (a field
    is added with the default that does what runs made before it did, or named in
    ``ExperimentConfig.ADDED`` with that value: :func:`~crowdpilot.config.with_added`) and the fields
    retired since dropped where they held the value that now always runs (:func:`~crowdpilot.config.without_retired`),
    so an upgrade alone does not refuse a run; as recorded when it does not load (a field since
    removed, or retired at another value: named as a difference)."""
    if not isinstance(recorded, dict):
        return recorded
    try:
        recorded = with_added(ExperimentConfig, without_retired(ExperimentConfig, recorded))
        return _jsonable(asdict(from_mapping(ExperimentConfig, recorded, source=str(path))))
    except ConfigError:
        return recorded


def _world_with_defaults(recorded: Any, path: Path) -> Any:
    """A run's recorded world with the simulator settings added since at their defaults (as
    :func:`_with_defaults` does for the config); the regions as recorded."""
    if not isinstance(recorded, dict) or not isinstance(recorded.get("config"), dict):
        return recorded
    return recorded | {"config": read_as_now(WorldConfig, recorded["config"], str(path))}


def open_run(root: str | Path) -> Run:
    """An existing run with the config it was made with (for ``evaluate``, ``report``, ``baselines``)."""
    path = Path(root) / "run.json"
    if not path.exists():
        raise RunError(f"{root}: not a crowdpilot run (no run.json)")
    try:
        config = json.loads(path.read_text())["config"]
    except (json.JSONDecodeError, KeyError) as exc:
        raise RunError(f"{path}: damaged ({exc})") from None
    config = with_added(ExperimentConfig, without_retired(ExperimentConfig, config))
    return Run(root, from_mapping(ExperimentConfig, config, source=str(path)))


Log = Callable[[str], None]
Progress = Callable[[str, int, int], None]  # (what, done, total)


@dataclass
class Context:
    """What every stage gets: the run, where to report, where rollouts run, and the sample cache
    (cached stem features per episode, shared by the stages of one process)."""

    run: Run
    log: Log
    progress: Progress
    backend: Backend
    cache: dict = field(default_factory=dict)


def _store(run: Run):
    from crowdpilot.data.store import EpisodeStore

    p = run.cfg.policy
    return EpisodeStore.create(run.root / "data", p.image_width, p.image_height)


def stage_collect(ctx: Context) -> None:
    from crowdpilot.data.collect import collect_expert
    from crowdpilot.sim.env import resolve_regions

    run, log, progress = ctx.run, ctx.log, ctx.progress
    cfg = run.cfg
    store = _store(run)
    count = [0]

    def frame() -> None:
        count[0] += 1
        if count[0] % 50 == 0:
            progress("expert frames", count[0], 0)

    collect_expert(store, [Scenario.parse(s) for s in cfg.demo_scenarios], resolve_regions(list(cfg.demo_regions)),
                   cfg.demo_episodes, cfg.seed, cfg.world, on_frame=frame, backend=ctx.backend, noise=cfg.demo_noise,
                   late=cfg.demo_late_bypass)
    log(f"collect: {len(store.episode_ids())} demonstrations in {store.root}")


def stage_bc(ctx: Context) -> None:
    from crowdpilot.learning.bc import epoch_batches, new_policy, train_bc
    from crowdpilot.learning.dataset import cache_episodes

    run, log, progress = ctx.run, ctx.log, ctx.progress
    cfg = run.cfg
    store = _store(run)
    demos = store.episode_ids()
    model = new_policy(cfg.policy, cfg.bc.seed)
    done = [0]

    def episode() -> None:
        done[0] += 1
        progress("caching demonstrations", done[0], len(demos))

    # the samples' seed is DAgger's: its iterations reuse this cache, and an episode has one set of samples
    samples = cache_episodes(store, demos, model, cfg.augment, cfg.dagger.seed, ctx.cache, on_episode=episode)
    steps = epoch_batches(cfg.bc, len(samples))
    rows = train_bc(model, samples, run.root / "bc.pt", cfg.bc, store.fingerprint(demos),
                    on_batch=lambda e, b: progress(f"behaviour cloning, epoch {e + 1}/{cfg.bc.epochs}", b + 1, steps))
    last = rows[-1]
    log(f"bc: {len(samples)} samples, {cfg.bc.epochs} epochs: meta accuracy {last['meta_acc']:.2f}, "
        f"steering {last['steer_acc']:.2f}, speed {last['speed_acc']:.2f}")


def _dagger_growth(store, stats: list[dict]) -> dict:
    from crowdpilot.evaluation.records import GrowthIteration
    from crowdpilot.labels import SubTask
    from crowdpilot.learning.aggregate import demonstration_stats

    rows, d_h, d_g = [], 0, {g.slug: 0 for g in SubTask}
    for s in [demonstration_stats(store), *stats]:
        d_h += s["added_d_h"]
        for g, n in s["added_d_g"].items():
            d_g[g] += n
        rows.append(GrowthIteration(
            iteration=s["iteration"], d_h=d_h, d_g=dict(d_g), added_d_h=s["added_d_h"], added_d_g=s["added_d_g"],
            interventions=s["interventions"], expert_labelled_frames=s["expert_labelled_frames"],
            learner_frames=s.get("learner_frames"), meta_agreed=s.get("meta_agreed")).to_json())
    return {"iterations": rows}


def _run_method(ctx: Context, method: str, out: Path, label_budget: tuple[int, ...] = ()) -> list[dict]:
    from crowdpilot.learning.dagger import run_dagger

    run = ctx.run
    cfg = dataclasses.replace(run.cfg.dagger, method=method, label_budget=label_budget)
    return run_dagger(_store(run), run.root / "bc.pt", out, cfg, run.cfg.world, run.cfg.augment, log=ctx.log,
                      cache=ctx.cache, backend=ctx.backend)


def _meta_mistakes(ctx: Context, folder: Path, source: str) -> dict:
    """Every policy of ``folder`` over the same frames: all of ``source``'s learner frames (see
    :func:`~crowdpilot.evaluation.offline.meta_mistakes`)."""
    from crowdpilot.evaluation.offline import meta_mistakes
    from crowdpilot.learning.aggregate import method_episodes
    from crowdpilot.policy.checkpoint import load_checkpoint

    store = _store(ctx.run)
    episodes = method_episodes(store, source)
    models = {name: load_checkpoint(path)[0] for name, _, path in _policies(folder, ctx.run.cfg.dagger.iterations)}
    done = [0]

    def episode() -> None:
        done[0] += 1
        ctx.progress("policies on the learner's frames", done[0], len(episodes))

    return meta_mistakes(models, store, episodes, every=META_EVERY, on_episode=episode)


def stage_dagger(ctx: Context) -> None:
    run = ctx.run
    stats = _run_method(ctx, "lfi", run.root / "dagger")
    growth = _dagger_growth(_store(run), stats) | {"meta_mistakes": _meta_mistakes(ctx, run.root / "dagger", "lfi")}
    (run.root / "growth.json").write_text(standard_json(growth, indent=1))


def _policies(folder: Path, iterations: int) -> list[tuple[str, int, str]]:
    return [(f"policy-{i:03d}", i, str(folder / f"policy-{i:03d}.pt")) for i in range(iterations + 1)]


def stage_evaluate(ctx: Context) -> None:
    run = ctx.run
    cfg = run.cfg
    ev = evaluate_policies(_policies(run.root / "dagger", cfg.dagger.iterations), run.root, cfg.evaluation,
                           cfg.world, ctx.backend, on_attempt=lambda d, n: ctx.progress("evaluation attempts", d, n))
    _log_success(ctx, "evaluate", ev)
    # the ceiling: the scripted expert drives the same attempts (no rendering: it reads the state)
    ceiling = evaluate_policies([("expert", None, EXPERT)], run.root / "expert",
                                dataclasses.replace(cfg.evaluation, clips_per_policy=0), cfg.world, ctx.backend,
                                clips=False, on_attempt=lambda d, n: ctx.progress("expert attempts", d, n))
    _log_success(ctx, "evaluate", ceiling)


def _log_success(ctx: Context, stage: str, evaluation: dict) -> None:
    for policy, row in success_table(evaluation).items():
        ctx.log(f"{stage}: {policy}: " + ", ".join(f"{s} {c['successes']}/{c['attempts']}" for s, c in row.items()))


def _method_success(evaluation: dict, policy: str) -> dict:
    return success_table(evaluation).get(policy, {})


def check_validation_roads(store, cfg: ExperimentConfig) -> None:
    """RunError unless no episode of ``store`` has the validation roads' layout (an episode's layout
    is drawn from its seed and the regions it was driven over: demonstrations over
    ``demo_regions``, the iterations over ``dagger.regions``)."""
    from crowdpilot.labels import Source
    from crowdpilot.sim.env import layout_seed_of

    layout = cfg.validation.layout_seed
    for ep in store.episode_ids():
        meta = store.meta(ep)
        if meta.get("seed") is None:
            continue
        regions = cfg.demo_regions if meta.get("source") == Source.EXPERT else cfg.dagger.regions
        if layout_seed_of(int(meta["seed"]), regions) == layout:
            raise RunError(f"{store.root}: episode {ep} was driven on the validation roads' layout "
                           f"(validation.layout_seed = {layout}); choose another layout_seed")


def evaluate_crowd(ctx: Context, recording: str) -> dict:
    """The protocol on the test roads with real people replayed beside the ORCA walkers
    (``scenario.recorded_crowd``, :mod:`crowdpilot.sim.recorded`): the last policy and the expert
    drive the run's attempts again, the same roads, seeds and encounters, into
    ``crowds/<recording>/`` (the expert in its ``expert/``); the report sets them beside ORCA's."""
    from crowdpilot.sim.recorded import load_recording

    run = ctx.run
    cfg = run.cfg
    if not run.done("dagger"):
        raise RunError(f"{run.root}: stage 'dagger' not finished; run `crowdpilot demo {run.root}` first")
    name = load_recording(recording, cfg.world.car.dt_s).name  # a clear error before anything is driven
    world = dataclasses.replace(cfg.world, scenario=dataclasses.replace(cfg.world.scenario, recorded_crowd=recording))
    out = run.root / "crowds" / Path(name).stem
    protocol = dataclasses.replace(cfg.evaluation, clips_per_policy=0)
    record = {"recorded_crowd": recording, "name": name}
    if (out / "crowd.json").is_file() and json.loads((out / "crowd.json").read_text()) != record:
        raise RunError(f"{out}: holds the attempts among another recording "
                       f"({json.loads((out / 'crowd.json').read_text()).get('recorded_crowd')!r}); "
                       "move it away or give the file another name")
    out.mkdir(parents=True, exist_ok=True)
    (out / "crowd.json").write_text(standard_json(record, indent=1))
    last = _policies(run.root / "dagger", cfg.dagger.iterations)[-1:]
    ev = evaluate_policies(last, out, protocol, world, ctx.backend, clips=False,
                           on_attempt=lambda d, n: ctx.progress(f"attempts among {name}", d, n))
    ceiling = evaluate_policies([("expert", None, EXPERT)], out / "expert", protocol, world, ctx.backend, clips=False,
                                on_attempt=lambda d, n: ctx.progress(f"expert attempts among {name}", d, n))
    _log_success(ctx, f"among {name}", ev)
    _log_success(ctx, f"among {name}", ceiling)
    return ev


def validate(ctx: Context, oracle_subtask: bool = False) -> dict:
    """The protocol on the validation roads for every policy of the run and for the expert
    (``validation/evaluation.json`` and ``validation/expert/``); returns the policies' evaluation.
    With ``oracle_subtask``, the diagnostic where the head of mu* acts at every step, the sub-task
    policies alone (``validation-oracle/``; the expert's ceiling is the same and not driven again)."""
    run = ctx.run
    cfg = run.cfg
    check_validation_roads(_store(run), cfg)
    out = run.root / ("validation-oracle" if oracle_subtask else "validation")
    ev = evaluate_policies(_policies(run.root / "dagger", cfg.dagger.iterations), out, cfg.validation, cfg.world,
                           ctx.backend, clips=False, on_attempt=lambda d, n: ctx.progress("validation attempts", d, n),
                           oracle_subtask=oracle_subtask)
    if oracle_subtask:
        _log_success(ctx, "validation, mu*'s head acting", ev)
        return ev
    ceiling = evaluate_policies([("expert", None, EXPERT)], out / "expert", cfg.validation, cfg.world, ctx.backend,
                                clips=False, on_attempt=lambda d, n: ctx.progress("expert attempts", d, n))
    _log_success(ctx, "validation", ev)
    _log_success(ctx, "validation", ceiling)
    return ev


def stage_baselines(ctx: Context) -> None:
    """Every named method from the same warm start; the LfI row is the main run's."""
    from crowdpilot.evaluation.records import BaselineIteration

    run, log, progress, backend = ctx.run, ctx.log, ctx.progress, ctx.backend
    cfg = run.cfg
    main = json.loads((run.root / "dagger" / "iterations.json").read_text())["iterations"]
    evaluation = json.loads((run.root / "evaluation.json").read_text())
    demo_labels = _dagger_growth(_store(run), [])["iterations"][0]["expert_labelled_frames"]

    def success(ev: dict, policy: str) -> dict[str, tuple[int, int]]:
        return {s: (c["successes"], c["attempts"]) for s, c in _method_success(ev, policy).items()}

    def rows(stats: list[dict], ev: dict) -> list[dict]:
        # iteration 0, the shared warm start, anchors every method's curve
        start = BaselineIteration(0, success(evaluation, "policy-000"), demo_labels, demo_labels, 0, 0.0, 0.0, 0.0)
        out, total = [start.to_json()], demo_labels
        for s in stats:
            total += s["expert_labelled_frames"]
            collect_s, train_s = s.get("collect_s", 0.0), s.get("train_s", 0.0)
            out.append(BaselineIteration(s["iteration"], success(ev, f"policy-{s['iteration']:03d}"),
                                         s["expert_labelled_frames"], total, s["interventions"], collect_s, train_s,
                                         round(collect_s + train_s, 2)).to_json())
        return out

    methods = {"lfi": {"label": METHODS["lfi"].label, "iterations": rows(main, evaluation)}}
    budget = tuple(s["expert_labelled_frames"] for s in main)
    for name in cfg.baselines:
        out = run.root / "baselines" / name
        stats = _run_method(ctx, name, out, budget if name == "bc" else ())
        protocol = dataclasses.replace(cfg.evaluation, clips_per_policy=0)
        ev = evaluate_policies(_policies(out, cfg.dagger.iterations)[1:], out, protocol, cfg.world, backend,
                               clips=False, on_attempt=lambda d, n, name=name: progress(f"{name} attempts", d, n))
        methods[name] = {"label": METHODS[name].label, "iterations": rows(stats, ev)}
        last = methods[name]["iterations"][-1]
        log(f"baselines: {name}: {last['cumulative_expert_labelled_frames']} expert-labelled frames, "
            + ", ".join(f"{s} {c['successes']}/{c['attempts']}" for s, c in last["success"].items()))
    (run.root / "baselines.json").write_text(standard_json({"format_version": 1, "methods": methods}, indent=1))


def stage_report(ctx: Context) -> None:
    from crowdpilot.evaluation.report import build_report

    paths = build_report(ctx.run.root)
    ctx.log(f"report: {paths.html}")


STAGE_FUNCTIONS = {"collect": stage_collect, "bc": stage_bc, "dagger": stage_dagger, "evaluate": stage_evaluate,
                   "baselines": stage_baselines, "report": stage_report}


def check_before_run(root: str | Path, cfg: ExperimentConfig, stages: tuple[str, ...] = STAGES) -> None:
    """ConfigError for what the dataclass checks cannot see (the policy's backbone and weights file),
    before the run folder holds the config: not once collection is done. A run whose behaviour
    cloning is recorded done needs neither again."""
    from crowdpilot.policy.model import check_policy_config

    if "bc" in stages and not _recorded_done(Path(root), "bc"):
        check_policy_config(cfg.policy)


def _recorded_done(root: Path, stage: str) -> bool:
    """Whether ``root/run.json`` already records ``stage`` as done (False when there is none to read)."""
    try:
        return bool(json.loads((root / "run.json").read_text())["stages"][stage]["done"])
    except (OSError, ValueError, KeyError, TypeError):
        return False


def run_experiment(root: str | Path, cfg: ExperimentConfig, backend: Backend = Backend(),
                   log: Log = print, progress: Progress = lambda what, done, total: None,
                   stages: tuple[str, ...] = STAGES) -> Run:
    """Run (or finish) the named stages of the experiment in ``root``; returns the run."""
    check_before_run(root, cfg, stages)
    run = Run(root, cfg)
    ctx = Context(run, log, progress, backend)
    for stage in STAGES:
        if stage not in stages or (stage == "baselines" and not cfg.baselines):
            continue
        if run.done(stage) and stage != "report":
            log(f"{stage}: done before, reused")
            continue
        t0 = time.perf_counter()
        STAGE_FUNCTIONS[stage](ctx)
        run.finish(stage, time.perf_counter() - t0)
    return run


def growth_summary(run: Run) -> list[str]:
    """One line per DAgger iteration (for the CLI's last lines): frames added, and D_h held to the
    situations (the driving policy's mistakes on its frames against the warm start's there)."""
    from crowdpilot.evaluation.records import MetaMistakes
    from crowdpilot.evaluation.report import against_warm_start

    path = run.root / "growth.json"
    if not path.exists():
        return []
    growth = json.loads(path.read_text())
    meta = growth.get("meta_mistakes")
    held = {r["iteration"]: r for r in against_warm_start(MetaMistakes.from_json(meta, path))} if meta else {}
    share = f" (one in {meta['every']})" if meta and meta["every"] > 1 else ""
    lines = []
    for it in growth["iterations"][1:]:
        line = (f"iteration {it['iteration']}: added D_h {it['added_d_h']}, D_g {sum(it['added_d_g'].values())} "
                f"({it['interventions']} takeovers)")
        if (r := held.get(it["iteration"])) is not None:
            line += (f"; on its frames{share} the policy that drove erred on {r['driving']:.0f}, the warm start on "
                     f"{r['warm_start']:.0f}")  # counts of frames, read as numbers
            if r["ratio"] is not None:
                line += f" (ratio {r['ratio']:.2f})"
        lines.append(line)
    return lines


def success_summary(run: Run) -> dict[str, float]:
    """policy -> successes per attempt over the success scenarios (for the CLI's last lines)."""
    ev = json.loads((run.root / "evaluation.json").read_text())
    out = {}
    for policy, row in success_table(ev).items():
        cells = [row[s] for s in SUCCESS_SCENARIOS if s in row]
        n = sum(c["attempts"] for c in cells)
        out[policy] = sum(c["successes"] for c in cells) / n if n else float("nan")
    return out
