"""Learn-from-intervention's components, one at a time and over several seeds, on the validation roads.

From a run folder whose behaviour cloning is done (``crowdpilot demo RUN`` at least through its
``bc`` stage), every variant runs the run's DAgger iterations from the same warm start with the
configuration changed in one place, once per seed (``[dagger] seed`` and its training seed: which
episodes are driven, the flips' noise, the order of the draws), and its final policy drives the
validation attempts (the training regions at the held-out layout, the same people for every
variant and seed). One DAgger run ranks nothing (two seeds of one setting were seen to differ by
10 of 48 attempts): the table pools the seeds, each cell with its 95% Wilson interval and the
per-seed counts, and compares each variant with the first on the same (seed, attempt) pairs by the
exact McNemar test. The warm start and the expert drive the same attempts, as floor and ceiling.

    python benchmarks/dagger_ablation.py RUN [--variants base,no_backtrack,...] [--seeds 0,1,2]
        [--attempts 0] [--workers 0]

Each variant and seed keeps its own store in ``RUN/dagger-ablation/<variant>/seed-<s>/`` (the run's
demonstrations as hard links, then its own iterations) and is reused when rerun: a killed run
resumes from its last finished iteration and attempt. A variant and seed took 5-10 minutes on
2 cores at the demo's size (3 iterations, then 48 validation attempts), by the machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

# overrides of the run's [dagger] table, as a TOML file would give them
VARIANTS: dict[str, dict] = {
    "base": {},
    # the intervention frame alone gets a*: nothing before it is relabelled
    "no_backtrack": {"backtrack_length": 0},
    "exponential": {"weight": "exponential"},
    "logarithmic": {"weight": "logarithmic"},
    # 2.5 s instead of 1: back to where the expert decides its bypass (9 m before the walker)
    "backtrack_25": {"backtrack_length": 25},
    # the iterations teach the meta-controller nothing: D_h left empty
    "no_d_h": {"teach_meta": False},
    # the iterations' own samples and action targets at their plain share of the loss
    "no_action_share": {"action_share": 0.0},
    "plain_merge": {"interactive_share": 0.0, "action_share": 0.0},
    # three times the demo's driving per iteration (15 minutes): about three times the takeovers
    "drive_900s": {"seconds_per_iteration": 900.0},
    # the expert hands control back after its correction instead of ending the episode
    "return": {"takeover": "return"},
    # a gentler fine-tuning: 2 passes at a peak of 1e-4 instead of 5 at 3e-4
    "gentle": {"train": {"epochs": 2, "lr": 1e-4}},
    # DAgger (Ross et al. 2011) instead of LfI: the expert labels every state the mixture visits
    "dagger": {"method": "dagger"},
}


def variant_config(dagger_table: dict, name: str, seed: int):
    """The run's ``[dagger]`` table (a mapping) with variant ``name``'s overrides at DAgger seed
    ``seed``, loaded as a DaggerConfig (``[dagger.train]`` merged, not replaced)."""
    from crowdpilot.config import from_mapping
    from crowdpilot.learning.dagger_config import DaggerConfig

    train = dagger_table["train"] | VARIANTS[name].get("train", {}) | {"seed": seed}
    over = VARIANTS[name] | {"seed": seed, "train": train}
    return from_mapping(DaggerConfig, dagger_table | over, source=f"variant {name}, seed {seed}")


def link_demonstrations(run_store, folder: Path):
    """A store in ``folder`` holding the run's demonstrations as hard links (episodes are never
    written after their commit), so each variant's iterations go into a store of their own."""
    from crowdpilot.data.store import EpisodeStore
    from crowdpilot.labels import Source

    store = EpisodeStore.create(folder, run_store.info["width"], run_store.info["height"], run_store.info["fps"],
                                run_store.info.get("crf", 0))
    have = set(store.episode_ids())
    for ep in run_store.episode_ids():
        meta = run_store.meta(ep)
        if meta.get("source") != Source.EXPERT or meta.get("iteration", 0) != 0 or ep in have:
            continue
        store.link(run_store, ep)
    return store


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run folder with its behaviour cloning done")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names of VARIANTS")
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated DAgger seeds")
    parser.add_argument("--attempts", type=int, default=0,
                        help="attempts per road and scenario (0: the run's validation.attempts)")
    parser.add_argument("--workers", type=int, default=0, help="rollout processes (0: one per core)")
    args = parser.parse_args()

    from crowdpilot.data.files import standard_json
    from crowdpilot.data.store import EpisodeStore
    from crowdpilot.drive.parallel import Backend
    from crowdpilot.errors import CrowdpilotError
    from crowdpilot.evaluation.protocol import EXPERT, evaluate_policies
    from crowdpilot.evaluation.stats import paired_change, wilson_interval
    from crowdpilot.experiment import check_validation_roads, open_run
    from crowdpilot.learning.aggregate import is_demonstration
    from crowdpilot.learning.dagger import run_dagger

    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"--variants: unknown {unknown[0]!r} (known: {', '.join(VARIANTS)})")
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        raise SystemExit(f"--seeds: {args.seeds!r} is not a comma-separated list of integers") from None
    if not seeds or min(seeds) < 0:
        raise SystemExit(f"--seeds: {args.seeds!r}: give at least one seed, none negative")
    try:
        run = open_run(args.run)
        if not run.done("bc"):
            raise SystemExit(f"{args.run}: stage 'bc' not finished; run `crowdpilot demo {args.run}` first")
        run_store = EpisodeStore.open(args.run / "data")
        check_validation_roads(run_store, run.cfg)
    except CrowdpilotError as exc:
        raise SystemExit(str(exc)) from None
    protocol = run.cfg.validation
    if args.attempts:
        protocol = dataclasses.replace(protocol, attempts=args.attempts)
    backend = Backend(kind="local", workers=args.workers)
    out = args.run / "dagger-ablation"
    warm = str(args.run / "bc.pt")
    key = lambda a: (a["road"], a["scenario"], a["attempt"])  # noqa: E731
    floor = evaluate_policies([("expert", None, EXPERT), ("warm-start", 0, warm)], out / "reference", protocol,
                              run.cfg.world, backend, clips=False)
    reference = {p: [a for a in floor["attempts"] if a["policy"] == p] for p in ("expert", "warm-start")}

    demo_ids = {e for e in run_store.episode_ids() if is_demonstration(run_store.meta(e))}
    records: dict[str, dict[int, list[dict]]] = {name: {} for name in names}
    growth: dict[str, list[list[dict]]] = {name: [] for name in names}
    dagger_table = dataclasses.asdict(run.cfg.dagger)
    for seed in seeds:  # every variant's first seed before any second: a short session still compares them
        # the demonstrations' samples at this seed: the same for every variant (none changes the
        # augmentation or the backbone, and a demonstration has no learner naming to weigh)
        demo_cache: dict = {}
        for name in names:
            cfg = variant_config(dagger_table, name, seed)
            folder = out / name / f"seed-{seed}"
            t0 = time.perf_counter()
            store = link_demonstrations(run_store, folder / "data")
            cache = dict(demo_cache)  # the iterations' episodes differ by variant under the same ids
            stats = run_dagger(store, warm, folder / "dagger", cfg, run.cfg.world, run.cfg.augment,
                               log=lambda s, tag=f"{name} seed {seed}": print(f"{tag}: {s}", flush=True),
                               cache=cache, backend=backend)
            demo_cache.update({e: cache[e] for e in demo_ids if e in cache})
            final = str(folder / "dagger" / f"policy-{cfg.iterations:03d}.pt")
            ev = evaluate_policies([(name, cfg.iterations, final)], folder / "validation", protocol, run.cfg.world,
                                   backend, clips=False)
            records[name][seed] = ev["attempts"]
            growth[name].append(stats)
            (folder / "variant.json").write_text(standard_json(
                {"overrides": VARIANTS[name], "seed": seed, "roads": ev["roads"], "layout_seed": protocol.layout_seed,
                 "seconds": round(time.perf_counter() - t0, 1)}, indent=1))

    scenarios = list(protocol.scenarios)
    first = names[0] if names else None
    print(f"validation roads {', '.join(floor['roads'])} at layout {protocol.layout_seed}, {protocol.attempts} "
          f"attempts a road and scenario; {run.cfg.dagger.iterations} iterations from {warm}; seeds "
          f"{', '.join(map(str, seeds))} pooled (per-seed counts in brackets)")
    print("| variant | " + " | ".join(scenarios) + " | expert-labelled frames added per iteration (mean) "
          f"| against {first} (pooled) |")
    print("|---" * (len(scenarios) + 3) + "|")
    for label in ("expert", "warm-start"):
        cells = []
        for s in scenarios:
            these = [a for a in reference[label] if a["scenario"] == s]
            k, n = sum(a["success"] for a in these), len(these)
            lo, hi = wilson_interval(k, n)
            cells.append(f"{k}/{n} ({100 * lo:.0f}-{100 * hi:.0f}%)")
        print(f"| {label} (the same attempts) | " + " | ".join(cells) + " | | |")
    for name in names:
        cells = []
        for s in scenarios:
            per_seed = [sum(a["success"] for a in records[name][seed] if a["scenario"] == s) for seed in seeds]
            n = sum(1 for seed in seeds for a in records[name][seed] if a["scenario"] == s)
            lo, hi = wilson_interval(sum(per_seed), n)
            cells.append(f"{sum(per_seed)}/{n} ({100 * lo:.0f}-{100 * hi:.0f}%) [{', '.join(map(str, per_seed))}]")
        labelled = [round(sum(st[i]["expert_labelled_frames"] for st in growth[name]) / len(seeds))
                    for i in range(len(growth[name][0]))]
        change = ""
        if first and name != first:
            ours = {(seed, *key(a)): a["success"] for seed in seeds for a in records[name][seed]}
            theirs = {(seed, *key(a)): a["success"] for seed in seeds for a in records[first][seed]}
            c = paired_change(ours, theirs)
            change = f"+{c.gained} / -{c.lost}, p = {c.p_value:.2f}"
        print(f"| {name} | " + " | ".join(cells) + f" | {', '.join(map(str, labelled))} | {change} |")


if __name__ == "__main__":
    main()
