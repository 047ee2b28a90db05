"""Behaviour cloning's components, one at a time, on the validation roads (never the test roads).

From a run folder whose demonstrations are collected (``crowdpilot demo RUN`` at least through its
``collect`` stage), every variant trains the warm start on the same demonstrations with the run's
configuration changed in one place, and drives the same validation attempts (the training regions
at the held-out layout ``validation.layout_seed``, the same people for every variant); the expert
drives them too, as the ceiling. Prints one row per variant: successful attempts per scenario with
95% Wilson intervals, and the McNemar test against the first variant on the same attempts. That
test counts the attempts' noise, not the training's: the ``bc_seed_*`` variants show how far the
training seed alone moves a row (at 12 attempts, 30-35 of 48 confronting). A variant at
``--attempts 12`` took ~6 minutes on 2 cores (one that records its own demonstrations ~8).
Variants are kept in ``RUN/ablation/<name>/`` and reused when rerun (a killed run resumes). A
variant that changes how the demonstrations are driven or how many there are (``COLLECTION``: the
late bypass, steering noise, their number and scenarios, the expert) records its own, from the same
seeds, in ``RUN/ablation/<name>/data`` (the demo's 48 in ~1 minute on 2 cores); one that changes
the expert is also judged by it, and that expert's own row follows.

    python benchmarks/ablation.py RUN [--variants base,state_head,...] [--attempts 6]

The variants (``VARIANTS``) are overrides of the run's configuration, as a TOML file would give them.
The learn-from-intervention ablations (backtrack shapes, D_h off) need DAgger iterations per
variant and are not in this table.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

VARIANTS: dict[str, dict] = {
    "base": {},
    "state_head": {"policy": {"state_head": True}, "bc": {"state_weight": 1.0}},
    "no_side_cameras": {"augment": {"side_cameras": False}},
    "no_flip": {"augment": {"flip": False}},
    "balanced": {"bc": {"balance": "subtask"}},
    "nominal_bypass": {"demo_late_bypass": {"share": 0.0}},
    # the image 0.5 s earlier beside the current one, joined on the frozen backbone's maps
    "motion_gap_5": {"policy": {"motion_gap": 5}},
    # wider heads
    "hidden_512": {"policy": {"hidden": 512}},
    # the side cameras' recovery: the steering that rejoins the centre line 1.5 m or 3 m ahead (2 m by default)
    "recovery_1_5": {"augment": {"recovery_distance_m": 1.5}},
    "recovery_3": {"augment": {"recovery_distance_m": 3.0}},
    "dropout_0_3": {"policy": {"dropout": 0.3}},
    # more demonstrations of every scenario, the run's seeds continued
    "demos_96": {"demo_episodes": 96},
    # the same training from other initial weights and sample orders: how far seeds alone move a row
    "bc_seed_1": {"bc": {"seed": 1}},
    "bc_seed_2": {"bc": {"seed": 2}},
    # an expert that yields to a crosser earlier (it demonstrates, labels and judges the attempts so)
    "yield_0_5": {"expert": {"yield_gain_per_s": 0.5}},
}
# the fields that change the demonstrations themselves: such a variant records its own; one that
# changes the expert is judged by its expert too, whose own row is printed beside it
COLLECTION = ("demo_late_bypass", "demo_noise", "demo_episodes", "demo_scenarios", "expert")


def variant_config(run_cfg, name: str):
    """The run's ExperimentConfig with variant ``name``'s overrides merged in, table by table."""
    from crowdpilot.config import from_mapping
    from crowdpilot.experiment import ExperimentConfig, _jsonable, _merged

    base = _jsonable(dataclasses.asdict(run_cfg))
    return from_mapping(ExperimentConfig, _merged(base, VARIANTS[name]), source=f"variant {name}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run folder with its demonstrations collected")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names of VARIANTS")
    parser.add_argument("--attempts", type=int, default=0, help="attempts per road and scenario (0: the run's "
                        "validation.attempts)")
    parser.add_argument("--workers", type=int, default=0, help="rollout processes (0: one per core)")
    args = parser.parse_args()

    from crowdpilot.data.collect import collect_expert
    from crowdpilot.data.files import standard_json
    from crowdpilot.data.store import EpisodeStore
    from crowdpilot.drive.parallel import Backend
    from crowdpilot.evaluation.protocol import EXPERT, evaluate_policies
    from crowdpilot.evaluation.stats import paired_change, wilson_interval
    from crowdpilot.experiment import check_validation_roads, open_run
    from crowdpilot.labels import Source
    from crowdpilot.learning.bc import new_policy, train_bc
    from crowdpilot.learning.dataset import cache_episodes
    from crowdpilot.sim.env import resolve_regions
    from crowdpilot.sim.scenarios import Scenario

    run = open_run(args.run)
    store = EpisodeStore.open(args.run / "data")
    demos = [e for e in store.episode_ids() if store.meta(e).get("source") == Source.EXPERT]
    check_validation_roads(store, run.cfg)
    protocol = run.cfg.validation
    if args.attempts:
        protocol = dataclasses.replace(protocol, attempts=args.attempts)
    backend = Backend(kind="local", workers=args.workers)
    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"--variants: unknown {unknown[0]!r} (known: {', '.join(VARIANTS)})")
    out = args.run / "ablation"
    records: dict[str, list[dict]] = {}
    ceiling = evaluate_policies([("expert", None, EXPERT)], out / "expert", protocol, run.cfg.world, backend,
                                clips=False)
    records["expert (ceiling)"] = ceiling["attempts"]
    for name in names:
        cfg = variant_config(run.cfg, name)
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        own, own_demos = store, demos
        if any(k in VARIANTS[name] for k in COLLECTION):  # its own demonstrations, the run's seeds
            own = EpisodeStore.create(folder / "data", cfg.policy.image_width, cfg.policy.image_height)
            collect_expert(own, [Scenario.parse(s) for s in cfg.demo_scenarios],
                           resolve_regions(list(cfg.demo_regions)), cfg.demo_episodes, cfg.seed, cfg.world,
                           backend=backend, noise=cfg.demo_noise, late=cfg.demo_late_bypass)
            own_demos = own.episode_ids()
        model = new_policy(cfg.policy, cfg.bc.seed)
        samples = cache_episodes(own, own_demos, model, cfg.augment, cfg.dagger.seed, {})
        train_bc(model, samples, folder / "bc.pt", cfg.bc, own.fingerprint(own_demos))
        ev = evaluate_policies([(name, 0, str(folder / "bc.pt"))], folder, protocol, cfg.world, backend, clips=False)
        (folder / "variant.json").write_text(standard_json({"overrides": VARIANTS[name], "roads": ev["roads"],
                                                         "layout_seed": protocol.layout_seed,
                                                         "seconds": time.perf_counter() - t0}, indent=1))
        records[name] = ev["attempts"]
        if "expert" in VARIANTS[name]:  # its own ceiling: another expert judges it
            own_ceiling = evaluate_policies([("expert", None, EXPERT)], folder / "expert", protocol, cfg.world, backend,
                                            clips=False)
            records[f"expert as in {name}"] = own_ceiling["attempts"]
    scenarios = list(protocol.scenarios)
    first = names[0] if names else None
    print(f"validation roads {', '.join(ceiling['roads'])} at layout {protocol.layout_seed}, "
          f"{protocol.attempts} attempts a road and scenario; behaviour cloning on {len(demos)} demonstrations")
    print("| variant | " + " | ".join(scenarios) + f" | against {first} (all) |")
    print("|---" * (len(scenarios) + 2) + "|")
    for name, attempts in records.items():
        cells = []
        for s in scenarios:
            these = [a for a in attempts if a["scenario"] == s]
            k, n = sum(a["success"] for a in these), len(these)
            lo, hi = wilson_interval(k, n) if n else (0.0, 1.0)
            cells.append(f"{k}/{n} ({100 * lo:.0f}-{100 * hi:.0f}%)")
        change = ""
        if first and name != first and name in VARIANTS:
            key = lambda a: (a["road"], a["scenario"], a["attempt"])  # noqa: E731
            c = paired_change({key(a): a["success"] for a in attempts}, {key(a): a["success"] for a in records[first]})
            change = f"+{c.gained} / -{c.lost}, p = {c.p_value:.2f}"
        print(f"| {name} | " + " | ".join(cells) + f" | {change} |")


if __name__ == "__main__":
    main()
