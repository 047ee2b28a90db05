"""Hierarchical behaviour cloning (Algorithm 1): train mu on D_h and each pi_g on D_g.

One loss per sample: the cross-entropy of the meta-controller against the one-hot ``mu*`` label,
plus, for samples with an action target, the cross-entropies of the steering and speed heads *of
the sample's sub-task g* against the soft (discretised Gaussian) targets; the other heads get no
gradient from it. Samples carry weights (1 for demonstrations; learn-from-intervention may lower
them). Only the trunk and heads train, on cached stem features, in bfloat16 autocast when asked.

Training is resumable: after every epoch the checkpoint is written with the optimizer state, the
epoch and ``complete: false``; a later call with the same data and config continues from it, and a
complete checkpoint is returned as is.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F

from crowdpilot import seeds
from crowdpilot.config import first_difference, require, require_positive, without_retired
from crowdpilot.data.files import standard_json
from crowdpilot.errors import CheckpointError, TrainingError
from crowdpilot.labels import SubTask
from crowdpilot.learning.conv_grad import matmul_weight_grads
from crowdpilot.learning.dataset import CachedSamples
from crowdpilot.policy.actions import ActionBins
from crowdpilot.policy.checkpoint import load_weights, policy_config, read_checkpoint, save_checkpoint
from crowdpilot.policy.model import N_TASKS, STATE_SCALES, HierarchicalPolicy, PolicyConfig
from crowdpilot.policy.runtime import cpu_has_bf16

log = logging.getLogger(__name__)
_WARNED: set[str] = set()  # the notes given in this process (once each)
BOARD_EVERY = 10  # batches between two TensorBoard points of the loss and the learning rate
BALANCE = ("none", "subtask")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings."""

    # toggles tried and retired (docs/experiments.md, "Toggles retired from the configuration"), each
    # with the value that always runs now: a checkpoint or run recorded with it at that value reads as made now
    RETIRED: ClassVar[dict[str, Any]] = {"meta_classes": "none", "schedule": "cosine"}

    epochs: int = 8
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0
    bf16: bool = True  # bfloat16 autocast where the CPU has bfloat16 units, else float32 (policy.runtime.cpu_has_bf16)
    # the trainable convolutions as matmuls (learning.conv_grad), in bf16 and float32: on the small
    # maps of the trunk oneDNN runs below the matmul rate (float32, AVX2, 64x48: 113 -> 161 samples/s)
    matmul_weight_grad: bool = True
    one_hot: bool = False  # plain one-hot action targets instead of the soft ones, for comparison
    samples_per_epoch: int = 0  # 0: every sample; else a fresh random subset of this many per epoch
    balance: str = "none"  # "subtask": every epoch draws the sub-tasks (mu*) equally often
    # tau of the post-hoc logit adjustment (Menon et al. 2021): once trained, the meta-controller's
    # logits get -tau log(the share of each sub-task in its loss) in eval mode, so it names a rare
    # sub-task wherever the image favours it more than its share of the frames does; 0: off
    meta_prior_correction: float = 0.0
    # the learning rate rises linearly over this share of the steps, then falls from lr to 0 (cosine,
    # see learning_rate), so the weights kept are not one draw of constant-rate SGD noise
    warmup_frac: float = 0.0
    # weight of the privileged-target loss (a policy with state_head; samples without targets add
    # nothing): the trunk learns to encode where the path and the nearest person are and how the
    # person moves, which the action heads' few informative frames alone do not teach it
    state_weight: float = 0.0

    def __post_init__(self) -> None:
        require_positive(self, "train", ("epochs", "batch_size", "lr"))
        require(self.weight_decay >= 0, "train.weight_decay", self.weight_decay, "must not be negative")
        require(self.samples_per_epoch >= 0, "train.samples_per_epoch", self.samples_per_epoch, "at least 0")
        require(self.balance in BALANCE, "train.balance", self.balance, f"one of {', '.join(BALANCE)}")
        require(0.0 <= self.warmup_frac < 1.0, "train.warmup_frac", self.warmup_frac, "within 0..1 (1 excluded)")
        require(self.state_weight >= 0, "train.state_weight", self.state_weight, "must not be negative")
        require(0.0 <= self.meta_prior_correction <= 4.0, "train.meta_prior_correction", self.meta_prior_correction,
                "within 0..4 (0: off, 1: the balanced-error adjustment)")


def new_policy(cfg: PolicyConfig, seed: int = 0) -> HierarchicalPolicy:
    """A freshly initialised policy; the same seed gives the same initial weights."""
    torch.manual_seed(seed)
    return HierarchicalPolicy(cfg)


def state_loss(pred: torch.Tensor, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample loss (B,) of the state head's output (B, 7) against privileged rows (B, 6) (NaN
    where unknown), and whether each sample had targets: the binary cross-entropy of "a person
    ahead" plus the smooth L1 of the path terms and, where someone is ahead, the person's terms,
    each in units of ``STATE_SCALES``."""
    known = ~torch.isnan(targets[:, 0])
    present = ~torch.isnan(targets[:, 2])
    scaled = torch.nan_to_num(targets / torch.tensor(STATE_SCALES)).float()
    err = F.smooth_l1_loss(pred[:, 1:], scaled, reduction="none")
    mask = torch.cat([known[:, None].expand(-1, 2), present[:, None].expand(-1, 4)], 1).float()
    bce = F.binary_cross_entropy_with_logits(pred[:, 0], present.float(), reduction="none")
    return torch.where(known, bce + (err * mask).sum(1), torch.zeros_like(bce)), known


class TrainStep(torch.nn.Module):
    """The trainable part of a policy as one module, stem features to (meta, steer, speed logits,
    state output or None): what :class:`~torch.nn.parallel.DistributedDataParallel` wraps, so a
    step's gradients are averaged over the processes."""

    def __init__(self, model: HierarchicalPolicy, with_state: bool = False):
        super().__init__()
        self.model, self.with_state = model, with_state and model.state is not None

    def forward(self, feats: torch.Tensor):
        z = self.model.trunk(feats)
        meta, steer, speed = self.model.head_logits(z)
        return meta, steer, speed, self.model.state(z) if self.with_state else None


def batch_loss(model: HierarchicalPolicy, feats: torch.Tensor, subtask: torch.Tensor, steer_target: torch.Tensor,
               speed_target: torch.Tensor, has_action: torch.Tensor, weight: torch.Tensor,
               meta_weight: torch.Tensor | None = None, targets: torch.Tensor | None = None,
               state_weight: float = 0.0, step: torch.nn.Module | None = None, weight_total: float | None = None):
    """(loss, stats) of one batch; targets are soft-label rows, stats are summed counts for accuracies.
    With ``state_weight`` and a state head, ``targets`` (privileged rows) add ``state_weight`` times
    :func:`state_loss` per sample. ``step`` runs the trainable part (a :class:`TrainStep`, perhaps
    wrapped for several processes); ``weight_total`` is the whole batch's weight when these rows are
    one process's share of it (the loss is then this share's part of the whole batch's mean)."""
    step = step if step is not None else TrainStep(model, state_weight > 0)
    meta, steer_logits, speed_logits, state_out = step(feats)
    meta, steer_logits, speed_logits = meta.float(), steer_logits.float(), speed_logits.float()
    rows = torch.arange(len(subtask))
    meta_ce = F.cross_entropy(meta, subtask, reduction="none")
    s_logp = steer_logits[rows, subtask].log_softmax(-1)
    v_logp = speed_logits[rows, subtask].log_softmax(-1)
    action_ce = -(steer_target * s_logp).sum(-1) - (speed_target * v_logp).sum(-1)
    meta_w = torch.ones_like(meta_ce) if meta_weight is None else meta_weight
    per_sample = meta_w * meta_ce + torch.where(has_action, action_ce, torch.zeros_like(action_ce))
    n_state, state_sum = 0, 0.0
    if state_weight > 0 and state_out is not None and targets is not None:
        s_loss, known = state_loss(state_out.float(), targets)
        per_sample = per_sample + state_weight * s_loss
        n_state, state_sum = int(known.sum()), float(s_loss.detach().sum())
    total = weight.sum() if weight_total is None else torch.tensor(weight_total)
    loss = (weight * per_sample).sum() / total.clamp_min(1e-9)
    with torch.no_grad():
        steer_right = (s_logp.argmax(-1) == steer_target.argmax(-1)) & has_action
        speed_right = (v_logp.argmax(-1) == speed_target.argmax(-1)) & has_action
        stats = {
            "n_state": n_state, "state_loss": state_sum,
            "n": len(subtask), "n_action": int(has_action.sum()), "n_meta": float(meta_w.sum()),
            "meta_ce": float((meta_w * meta_ce).sum()), "action_ce": float(action_ce[has_action].sum()),
            "meta_correct": float((meta_w * (meta.argmax(-1) == subtask)).sum()),
            "steer_correct": int(steer_right.sum()), "speed_correct": int(speed_right.sum()),
            # per sub-task head (for TensorBoard): targets, and right steering and speed bins
            "head_n": torch.bincount(subtask[has_action], minlength=N_TASKS),
            "head_steer": torch.bincount(subtask[steer_right], minlength=N_TASKS),
            "head_speed": torch.bincount(subtask[speed_right], minlength=N_TASKS),
        }
    return loss, stats


def soft_targets(samples: CachedSamples, bins: ActionBins, one_hot: bool = False):
    """(steer, speed, has_action): the samples' soft-label rows (float32) and which have a target."""
    if one_hot:
        bins = dataclasses.replace(bins, steer_sigma_deg=0.0, speed_sigma_mps=0.0)
    steer, speed = samples.steer_deg.numpy(), samples.speed_mps.numpy()
    has_action = ~np.isnan(steer)
    s = torch.from_numpy(bins.steer_labels(np.nan_to_num(steer)).astype(np.float32))
    v = torch.from_numpy(bins.speed_labels(np.nan_to_num(speed)).astype(np.float32))
    return s, v, torch.from_numpy(has_action)


def epoch_order(subtask: np.ndarray, cfg: TrainConfig, epoch: int) -> torch.Tensor:
    """The sample indices of one epoch (``samples_per_epoch`` of them, or as many as there are samples).

    ``balance="none"``: a permutation (cut to ``samples_per_epoch``). ``"subtask"``: drawn with
    replacement so that every sub-task present is drawn equally often, as conditional imitation
    learning balances its command branches (Codevilla et al. 2018): a walker is in view for a few
    seconds of an episode, so unbalanced, path following outweighs confronting about ten to one.
    """
    n = len(subtask)
    rng = np.random.default_rng(seeds.epoch(cfg.seed, epoch))
    if cfg.balance == "none":
        order = rng.permutation(n)
        return torch.from_numpy(order[:cfg.samples_per_epoch] if cfg.samples_per_epoch else order)
    p = draw_probabilities(subtask, cfg)
    return torch.from_numpy(rng.choice(n, size=cfg.samples_per_epoch or n, replace=True, p=p))


def draw_probabilities(subtask: np.ndarray, cfg: TrainConfig) -> np.ndarray:
    """The chance (N,) that :func:`epoch_order` draws each sample at one draw (uniform without a
    sub-task balance)."""
    p = np.ones(len(subtask))
    if cfg.balance == "subtask":
        counts = np.bincount(subtask, minlength=int(subtask.max(initial=0)) + 1)
        p = p / counts[subtask]
    return p / p.sum()


def meta_prior_offset(subtask: torch.Tensor, meta_w: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """-tau log(prior) (N_TASKS,): ``prior`` is each sub-task's share of the meta-controller's loss as
    training drew it (draw chance times the meta weight); a sub-task absent from it gets 0."""
    p = draw_probabilities(subtask.numpy(), cfg) * meta_w.double().numpy()
    prior = np.bincount(subtask.numpy(), weights=p, minlength=N_TASKS)[:N_TASKS]
    offset = np.zeros(N_TASKS)
    present = prior > 0
    if cfg.meta_prior_correction and present.any():
        logp = np.log(prior[present] / prior.sum())
        offset[present] = -cfg.meta_prior_correction * (logp - logp.mean())
    return torch.tensor(offset, dtype=torch.float32)


def epoch_batches(cfg: TrainConfig, n: int) -> int:
    """The batches one epoch trains on, of ``n`` samples, as :func:`epoch_order` draws them."""
    per_epoch = cfg.samples_per_epoch or n
    if cfg.balance == "none":
        per_epoch = min(per_epoch, n)  # a permutation, cut
    return (per_epoch + cfg.batch_size - 1) // cfg.batch_size


def learning_rate(cfg: TrainConfig, step: int, total_steps: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based) of a run of ``total_steps``.

    A linear rise over the first ``warmup_frac`` of the steps, then ``lr * (1 + cos(pi * p)) / 2``
    with p the progress through the remaining steps, so the last step is taken at a rate near 0
    (Loshchilov and Hutter's SGDR without restarts). A function of the step alone: a resumed run
    continues on the same curve.
    """
    return cosine_rate(cfg.lr, cfg.warmup_frac, step, total_steps)


def cosine_rate(lr: float, warmup_frac: float, step: int, total_steps: int) -> float:
    """:func:`learning_rate`'s curve for any optimiser: peak ``lr``, warm-up share ``warmup_frac``."""
    warmup = int(warmup_frac * total_steps)
    if step < warmup:
        return lr * (step + 1) / (warmup + 1)
    p = (step - warmup) / max(total_steps - warmup, 1)
    return lr * 0.5 * (1.0 + math.cos(math.pi * p))


def _epoch_row(epoch: int, stats: dict, seconds: float) -> dict:
    na, nm = max(stats["n_action"], 1), max(stats["n_meta"], 1)
    return {"epoch": epoch, "meta_ce": stats["meta_ce"] / nm, "action_ce": stats["action_ce"] / na,
            "meta_acc": stats["meta_correct"] / nm, "steer_acc": stats["steer_correct"] / na,
            "speed_acc": stats["speed_correct"] / na, "state_loss": stats["state_loss"] / max(stats["n_state"], 1),
            "samples_per_s": stats["n"] / max(seconds, 1e-9),
            "seconds": seconds}


def train_bc(model: HierarchicalPolicy, samples: CachedSamples, out: str | Path, cfg: TrainConfig = TrainConfig(),
             dataset_fingerprint: str | None = None,
             on_batch: Callable[[int, int], None] | None = None) -> list[dict]:
    """Train ``model`` on ``samples``; writes ``out`` (checkpoint) and ``out``.csv (per-epoch log).

    Returns the per-epoch log rows (those of earlier, resumed epochs included). ``cfg.bf16`` on a CPU
    without bfloat16 units trains in float32 (the checkpoint's training config says which ran).
    """
    out = Path(out)
    if len(samples) == 0:
        raise TrainingError(f"{out}: no labelled samples to train on")
    if cfg.bf16 and not cpu_has_bf16():
        cfg = dataclasses.replace(cfg, bf16=False)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    start, rows = 0, []
    if out.exists():
        payload = read_checkpoint(out)
        training = payload.get("training", {})
        if policy_config(payload, out) != model.cfg or payload.get("dataset_fingerprint") != dataset_fingerprint:
            raise CheckpointError(f"{out}: exists for other data or another config; delete it or write elsewhere")
        _check_training_config(out, training.get("config"), cfg)
        load_weights(model, payload["state_dict"])
        if training.get("complete"):
            return training.get("log", [])
        opt.load_state_dict(payload["optimizer"])
        start, rows = int(training.get("epoch", 0)), list(training.get("log", []))
    with matmul_weight_grads(model) if cfg.matmul_weight_grad else contextlib.nullcontext():
        _train_epochs(model, samples, out, cfg, dataset_fingerprint, opt, start, rows, on_batch)
    return rows


def _check_training_config(out: Path, recorded: dict | None, cfg: TrainConfig) -> None:
    """CheckpointError if ``out`` was trained (or begun) with another training config than ``cfg``:
    a finished one would be returned unchanged, a begun one resumed under other settings. ``bf16``
    is the machine's choice, not compared; checkpoints that recorded no config are not checked, and a
    retired field recorded at the value that runs now is no difference (:func:`without_retired`)."""
    if recorded is None:
        return
    have = {k: v for k, v in without_retired(TrainConfig, json.loads(standard_json(recorded))).items() if k != "bf16"}
    want = {k: v for k, v in json.loads(standard_json(asdict(cfg))).items() if k != "bf16"}
    if have != want:
        raise CheckpointError(f"{out}: trained with another training config ({first_difference(have, want, 'train')}); "
                              "delete it or write elsewhere")


def _train_epochs(model: HierarchicalPolicy, samples: CachedSamples, out: Path, cfg: TrainConfig,
                  dataset_fingerprint: str | None, opt: torch.optim.Optimizer, start: int, rows: list[dict],
                  on_batch: Callable[[int, int], None] | None) -> None:
    n = len(samples)
    log_path = out.with_suffix(out.suffix + ".csv")
    steer_t, speed_t, has_action = soft_targets(samples, model.cfg.bins, cfg.one_hot)
    steps = epoch_batches(cfg, n)
    rank, size = process_group()
    board = _board(out) if rank == 0 else None
    try:
        step = TrainStep(model, cfg.state_weight > 0)
        if size > 1:
            if torch.cuda.is_available():  # batch-norm statistics over the whole batch; gloo on CPUs has no such op
                step = torch.nn.SyncBatchNorm.convert_sync_batchnorm(step)
            step = torch.nn.parallel.DistributedDataParallel(step)
        for epoch in range(start, cfg.epochs):
            torch.manual_seed(seeds.epoch(cfg.seed, epoch))
            order = epoch_order(samples.subtask.numpy(), cfg, epoch)  # the same on every process
            model.train()
            totals: dict[str, float] = {}
            t0 = time.perf_counter()
            for b in range(steps):
                batch = order[b * cfg.batch_size:(b + 1) * cfg.batch_size]
                idx = batch[rank::size]  # this process's share of the batch
                for group in opt.param_groups:
                    group["lr"] = learning_rate(cfg, epoch * steps + b, cfg.epochs * steps)
                # bf16: the trunk's convolutions take NHWC bfloat16 as it is (learning.conv_grad), one copy here
                feats = (samples.features[idx].to(torch.bfloat16, memory_format=torch.channels_last) if cfg.bf16
                         else samples.features[idx].float())
                # the loss of a share is its part of the batch's weighted mean, times the processes (whose
                # gradients DistributedDataParallel averages): the step of one process on the whole batch
                whole = float(samples.weight[batch].sum()) / size if size > 1 else None
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                    loss, stats = batch_loss(model, feats, samples.subtask[idx], steer_t[idx], speed_t[idx],
                                             has_action[idx], samples.weight[idx], samples.meta_weight[idx],
                                             samples.targets[idx], cfg.state_weight, step, whole)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                for k, v in stats.items():
                    totals[k] = totals.get(k, 0) + v
                if board is not None and b % BOARD_EVERY == 0:
                    board.add_scalar("train/loss", float(loss.detach()), epoch * steps + b)
                    board.add_scalar("train/learning_rate", opt.param_groups[0]["lr"], epoch * steps + b)
                if on_batch:
                    on_batch(epoch, b)
            if size > 1:
                totals = _sum_over_processes(totals)
            rows.append(_epoch_row(epoch + 1, totals, time.perf_counter() - t0))
            complete = epoch + 1 == cfg.epochs
            if complete:
                model.meta_offset.copy_(meta_prior_offset(samples.subtask, samples.meta_weight, cfg))
            if rank != 0:
                continue  # the first process writes the log and the checkpoint
            _write_log(log_path, rows)
            if board is not None:
                _board_epoch(board, rows[-1], totals, (epoch + 1) * steps)
            save_checkpoint(out, model, dataset_fingerprint,
                            training={"epoch": epoch + 1, "complete": complete, "log": rows,
                                      "config": asdict(cfg), "samples": n, **({"processes": size} if size > 1 else {})},
                            optimizer=None if complete else opt.state_dict())  # a finished run needs no resume state
    finally:
        if board is not None:
            board.close()
    if size > 1:  # not on an error: a process that failed would leave the others waiting here
        torch.distributed.barrier()  # the last checkpoint is written before any process goes on


def process_group() -> tuple[int, int]:
    """(rank, world size) of this process in torch.distributed's default group; (0, 1) without one."""
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_process_group_from_env() -> tuple[int, int]:
    """Join the process group ``torchrun`` describes (``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``...):
    NCCL with CUDA, else gloo; (0, 1) and nothing done for a single process."""
    import os

    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return process_group()


def _sum_over_processes(totals: dict) -> dict:
    """An epoch's counts summed over the processes (each counted its share of every batch)."""
    keys = sorted(totals)
    flat = torch.cat([torch.as_tensor(totals[k], dtype=torch.float64).reshape(-1) for k in keys])
    torch.distributed.all_reduce(flat)
    out, i = {}, 0
    for k in keys:
        n = torch.as_tensor(totals[k]).numel()
        v = flat[i:i + n]
        out[k] = v.to(torch.int64) if isinstance(totals[k], torch.Tensor) else float(v[0])
        i += n
    return out


def _board(out: Path):
    """A TensorBoard writer for ``out``'s training (``<out>.tb/``, beside the CSV log), or None
    without the ``tensorboard`` package (the ``tensorboard`` extra)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        if "tensorboard" not in _WARNED:
            _WARNED.add("tensorboard")
            log.info("no tensorboard package: training logs to CSV only (pip install crowdpilot[tensorboard])")
        return None
    return SummaryWriter(log_dir=str(out) + ".tb")


def _board_epoch(board, row: dict, totals: dict, step: int) -> None:
    """One epoch's figures: the CSV row's losses, accuracies and speed, and each head's accuracies."""
    for key in ("meta_ce", "action_ce", "state_loss"):
        board.add_scalar(f"loss/{key}", row[key], step)
    for key in ("meta_acc", "steer_acc", "speed_acc"):
        board.add_scalar(f"accuracy/{key}", row[key], step)
    board.add_scalar("speed/samples_per_s", row["samples_per_s"], step)
    n = totals["head_n"].clamp_min(1)
    for g in SubTask:
        if int(totals["head_n"][g]):
            board.add_scalar(f"accuracy_{g.slug}/steer", float(totals["head_steer"][g] / n[g]), step)
            board.add_scalar(f"accuracy_{g.slug}/speed", float(totals["head_speed"][g] / n[g]), step)
    board.flush()


def _write_log(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
