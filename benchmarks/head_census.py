"""What one sub-task head does on recorded frames against what the expert asked there, by the
distance to the nearest person ahead (the frames' privileged targets, ``state.parquet``).

For every centre-camera frame of ``--source`` episodes whose ``mu*`` is ``--subtask``, the head of
that sub-task acts (whatever the meta-controller says) and its decoded steering and speed are set
beside the expert's. Prints one row per metre band: frames, the mean |lateral place| of the person
in the car's frame and of the car on its path (m), the mean |steering| asked and given (degrees),
how often the head steers the expert's way where the expert asks more than 3 degrees, and the
mean speeds (m/s); where the expert asks more than 4 degrees, the head's steering probability
on the expert's side, the other side and straight (a head that knows to swerve but not where
splits its mass); then the correlations of the head's and the expert's steering with the car's
place on the path and with the person's lateral place, per band of distance, which tell a head
that centres the car on the path from one that steers around the person.

    python benchmarks/head_census.py RUN/data RUN/bc.pt [--source expert] [--subtask confronting]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def census(store_root: str, checkpoint: str, source: str, subtask: str) -> np.ndarray:
    """Rows (distance m, person lateral m, car path offset m, expert steer, head steer, expert
    speed, head speed, and the head's steering probability on the expert's side, the other side and
    the straight bin), one per frame."""
    from crowdpilot.data.store import EpisodeStore
    from crowdpilot.labels import SubTask
    from crowdpilot.policy.actions import decode_peak
    from crowdpilot.policy.checkpoint import load_checkpoint
    from crowdpilot.sim.privileged import TARGET_FIELDS

    names = {t.slug: t for t in SubTask}
    if subtask not in names:
        raise SystemExit(f"--subtask {subtask!r}: one of {', '.join(names)}")
    g = names[subtask]
    model, _ = load_checkpoint(checkpoint)
    model.eval()
    store = EpisodeStore.open(store_root)
    col = {name: i for i, name in enumerate(TARGET_FIELDS)}
    bins = model.cfg.bins
    rows = []
    for episode in store.episode_ids():
        if store.meta(episode).get("source") != source:
            continue
        targets = store.scene_targets(episode)
        if targets is None:
            continue
        frames = store.frames(episode)
        keep = np.flatnonzero(np.asarray(frames.column("subtask_expert").to_pylist()) == int(g))
        if not len(keep):
            continue
        images = store.images(episode, "center")[keep]
        with torch.no_grad():
            _, steer, speed = model(torch.as_tensor(images))
        probs = steer[:, int(g)].softmax(-1).numpy()
        head_steer = decode_peak(probs, bins.steer_centres_deg)
        head_speed = decode_peak(speed[:, int(g)].softmax(-1).numpy(), bins.speed_centres_mps)
        expert_steer = np.asarray(frames.column("expert_steer_deg").to_pylist())[keep]
        expert_speed = np.asarray(frames.column("expert_speed_mps").to_pylist())[keep]
        t = targets[keep]
        # the head's probability on the bins beside straight on the expert's side, on the other, and straight
        centres = np.asarray(bins.steer_centres_deg)
        side = np.sign(expert_steer)[:, None]
        aside = np.abs(centres)[None] > 2.0
        mass = [(probs * ((np.sign(centres)[None] == side) & aside)).sum(1),
                (probs * ((np.sign(centres)[None] == -side) & aside)).sum(1), (probs * ~aside).sum(1)]
        rows.append(np.column_stack([t[:, col["ped_x_m"]], t[:, col["ped_y_m"]], t[:, col["path_d_m"]],
                                     expert_steer, head_steer, expert_speed, head_speed, *mass]))
    if not rows:
        raise SystemExit(f"{store_root}: no {source} frames whose mu* is {subtask}")
    return np.concatenate(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", help="an episode store (RUN/data)")
    parser.add_argument("checkpoint", help="a policy checkpoint (.pt)")
    parser.add_argument("--source", default="expert", help="episodes of this source: expert (demonstrations), lfi, ...")
    parser.add_argument("--subtask", default="confronting", help="the sub-task whose frames and head to look at")
    args = parser.parse_args()
    r = census(args.store, args.checkpoint, args.source, args.subtask)
    print(f"{len(r)} frames of {args.source} episodes, mu* {args.subtask}, the {args.subtask} head acting")
    print("ahead m  frames  |person y| |car d|  |steer| asked given  same way (asked > 3 deg)  speed asked given")
    for lo in range(0, 12):
        x = r[(r[:, 0] >= lo) & (r[:, 0] < lo + 1)]
        if not len(x):
            continue
        big = np.abs(x[:, 3]) > 3
        way = "-"
        if big.any():
            way = f"{np.mean(np.sign(x[big, 3]) == np.sign(x[big, 4])):.2f} of {int(big.sum()):4d}"
        print(f"{lo:3d}-{lo + 1:<3d} {len(x):7d}  {np.abs(x[:, 1]).mean():9.2f} {np.abs(x[:, 2]).mean():6.2f}  "
              f"{np.abs(x[:, 3]).mean():12.1f} {np.abs(x[:, 4]).mean():5.1f}  {way:>25}  "
              f"{x[:, 5].mean():11.2f} {x[:, 6].mean():5.2f}")
    asked = r[np.abs(r[:, 3]) > 4]
    print("where the expert asks more than 4 deg: the head's steering probability on the expert's side / "
          "the other side / straight")
    for lo, hi in ((0, 4), (4, 7), (7, 12)):
        x = asked[(asked[:, 0] >= lo) & (asked[:, 0] < hi)]
        if len(x):
            print(f"{lo}-{hi} m ({len(x)} frames): {x[:, 7].mean():.2f} / {x[:, 8].mean():.2f} / {x[:, 9].mean():.2f}")
    print("correlation of steering with: the car's path offset (head, expert) | "
          "the person's lateral place (head, expert)")
    for lo, hi in ((1, 4), (4, 7), (7, 10)):
        x = r[(r[:, 0] >= lo) & (r[:, 0] < hi)]
        if len(x) < 3:
            continue
        c = lambda a, b: float(np.corrcoef(a, b)[0, 1])  # noqa: E731
        print(f"{lo}-{hi} m ({len(x)} frames): {c(x[:, 4], x[:, 2]):+.2f}, {c(x[:, 3], x[:, 2]):+.2f} | "
              f"{c(x[:, 4], x[:, 1]):+.2f}, {c(x[:, 3], x[:, 1]):+.2f}")


if __name__ == "__main__":
    main()
