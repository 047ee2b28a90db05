"""How much the method's own samples (its iterations' frames, beside the demonstrations) weigh in
training: a least share of the loss weight (:func:`balanced`), a least share of each head's action
loss (:func:`action_weighted`), or no meta-controller term (:func:`without_meta`, the D_h ablation).
``own`` is a per-sample mask in the samples' order."""

from __future__ import annotations

import dataclasses

import torch

from crowdpilot.learning.dataset import CachedSamples


def share_factor(w_own: float, w_rest: float, share: float) -> float:
    """What to multiply the own weight ``w_own`` by so it is ``share`` of ``w_own + w_rest``; 1.0
    when it already is at least that (weights are raised, never lowered) or there is none."""
    if share <= 0 or w_own <= 0 or w_own / (w_own + w_rest) >= share:
        return 1.0
    return share / (1 - share) * w_rest / w_own


def balanced(samples: CachedSamples, own: list[bool], share: float) -> CachedSamples:
    """Raise the weight of the method's own samples to at least ``share`` of the total (never lower it).

    A few hundred relabelled frames beside tens of thousands of demonstrations barely move training
    (the imbalance Intervention Weighted Regression, Mandlekar et al. 2020, corrects); the same rule
    applies to every method, so comparisons stay fair.
    """
    mask = torch.tensor(own, dtype=torch.bool)
    factor = share_factor(float(samples.weight[mask].sum()), float(samples.weight[~mask].sum()), share)
    if factor == 1.0:
        return samples
    weight = samples.weight.clone()
    weight[mask] *= factor
    return dataclasses.replace(samples, weight=weight)


def without_meta(samples: CachedSamples, own: list[bool]) -> CachedSamples:
    """The method's own samples with no meta-controller term (``teach_meta`` off: D_h left empty);
    those that carried nothing else get no weight, so they leave the loss's normaliser too."""
    mask = torch.tensor(own, dtype=torch.bool)
    meta_weight, weight = samples.meta_weight.clone(), samples.weight.clone()
    meta_weight[mask] = 0.0
    weight[mask & torch.isnan(samples.steer_deg)] = 0.0
    return dataclasses.replace(samples, meta_weight=meta_weight, weight=weight)


def action_weighted(samples: CachedSamples, own: list[bool], share: float) -> CachedSamples:
    """Raise the action loss of the method's own action targets (its D_g) to at least ``share`` of
    each sub-task head's action loss (never lower it); the meta-controller's loss stays as it was.

    A head's loss is the weighted sum over the samples of its sub-task that carry a target, so for
    each sub-task g the own targets' weight is scaled by :func:`share_factor` (``share / (1 - share)
    * W_rest / W_own``);
    their ``meta_weight`` is divided by the same factor, which leaves their meta-controller term
    (``weight * meta_weight * CE``) unchanged (the training log's meta accuracy, which counts
    samples by ``meta_weight``, then counts these at 1 / factor). This is Intervention Weighted
    Regression's balance (Mandlekar et al. 2020) applied per head: at the demo's size an iteration
    relabels ~40 frames of confronting beside the demonstrations' ~900, and merged plainly they
    barely move the head.
    """
    mask = torch.tensor(own, dtype=torch.bool) & ~torch.isnan(samples.steer_deg)
    if share <= 0 or not mask.any():
        return samples
    weight, meta_weight = samples.weight.clone(), samples.meta_weight.clone()
    for g in torch.unique(samples.subtask[mask]):
        head = (samples.subtask == g) & ~torch.isnan(samples.steer_deg)
        mine, rest = head & mask, head & ~mask
        factor = share_factor(float(weight[mine].sum()), float(weight[rest].sum()), share)
        weight[mine] *= factor
        meta_weight[mine] /= factor
    return dataclasses.replace(samples, weight=weight, meta_weight=meta_weight)
