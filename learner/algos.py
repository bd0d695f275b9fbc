"""The GRPO update math of SPEC 6 as pure tensor functions.

Everything here takes tensors and explicit scalars and returns tensors: no config objects, no
`.item()`, no logging, no model. It imports only torch. Shapes use G = responses in a group and
T = padded response length; `mask` marks each response's valid (non-pad, response-only) tokens.

Contract (SPEC 6; the aggregation equals TRL's `loss_type="grpo"` only when every group has the
same size, since TRL averages over all responses of the batch while groups here weigh equally):
- advantage `A_i = (r_i - mean r) / (std r + eps)`, std with Bessel's correction;
- per token `rho = exp(logp - old_logp)`, `surrogate = min(rho*A, clip(rho, 1-eps, 1+eps)*A)`;
- k3 KL to the reference `kl = exp(d) - d - 1` with `d = ref_logp - logp` (non-negative; computed as
  `expm1(d) - d`, which stays >= 0 in float);
- per-token objective `surrogate - beta*kl`, mean over each response's valid tokens, then mean
  over the G responses of the group, then mean over the groups of the mini-batch; loss = -objective.

Settled here (SPEC leaves them open):
- a group of one response has no spread: its advantage is 0 (Bessel's std of one value is NaN);
- a group of equal rewards has advantage exactly 0, whatever the rounding of its mean;
- a response with no valid token contributes 0 to its group's mean (it still counts in G), so an
  empty response can never produce NaN;
- the stats are detached diagnostics over all valid tokens of the group (token-weighted).
"""
from __future__ import annotations

import torch


def group_advantages(rewards: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    """Group-normalised advantages.

    rewards: (G,) float. Returns (G,): `(r - mean) / (std + eps)` with Bessel's correction.
    For G == 1 the advantage is 0 (there is nothing to compare against), not NaN.
    """
    rewards = rewards.to(torch.float32) if not rewards.is_floating_point() else rewards
    if rewards.numel() < 2:
        return torch.zeros_like(rewards)
    # Equal rewards are exactly 0: a float32 mean of equal values can be one ulp off, and that ulp
    # over (0 + eps) would be a same-sign advantage of ~1e-3 that AdamW turns into a full step.
    spread = rewards.max() > rewards.min()
    centred = torch.where(spread, rewards - rewards.mean(), torch.zeros_like(rewards))
    return centred / (rewards.std(unbiased=True) + eps)


def _masked_response_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """values, mask: (G, T). Returns (G,): the mean of each row over its masked tokens (0 if none)."""
    counts = mask.sum(dim=1)
    totals = (values * mask).sum(dim=1)
    return totals / counts.clamp(min=1)


def policy_loss(
    logp: torch.Tensor,
    old_logp: torch.Tensor,
    ref_logp: torch.Tensor,
    advantages: torch.Tensor,
    mask: torch.Tensor,
    clip_eps: float = 0.2,
    beta: float = 0.001,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Clipped GRPO loss of one group.

    logp: (G, T) token log-probs under the policy being trained (the only input that needs grad).
    old_logp: (G, T) under pi_old; ref_logp: (G, T) under pi_ref; advantages: (G,);
    mask: (G, T) bool/0-1, True on valid response tokens. Padded positions may hold any finite
    value or even inf/NaN: they are replaced before any arithmetic, so they never reach the loss.
    Returns (loss: () tensor, stats: dict of detached () tensors).
    """
    maskf = mask.to(logp.dtype)
    valid = maskf > 0
    zeros = torch.zeros_like(logp)
    # Padding is neutralised first so that 0 * inf cannot leak NaN into the sums or the gradient.
    logp_v = torch.where(valid, logp, zeros)
    old_v = torch.where(valid, old_logp.detach().to(logp.dtype), zeros)
    ref_v = torch.where(valid, ref_logp.detach().to(logp.dtype), zeros)
    adv = advantages.detach().to(logp.dtype).unsqueeze(1)

    ratio = torch.exp(logp_v - old_v)
    clipped_ratio = torch.clamp(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
    surrogate = torch.minimum(ratio * adv, clipped_ratio * adv)
    d = ref_v - logp_v
    kl = torch.expm1(d) - d  # = exp(d) - d - 1; never below 0 in float, which exp(d) - d - 1 is near d = 0
    per_token = surrogate - beta * kl

    objective = _masked_response_mean(per_token, maskf).mean()
    loss = -objective
    stats = _loss_stats(ratio.detach(), kl.detach(), surrogate.detach(), adv, valid, clip_eps)
    return loss, stats


def _loss_stats(
    ratio: torch.Tensor,
    kl: torch.Tensor,
    surrogate: torch.Tensor,
    adv: torch.Tensor,
    valid: torch.Tensor,
    clip_eps: float,
) -> dict[str, torch.Tensor]:
    """Token-weighted diagnostics over the valid tokens of one group; all (G, T) but adv (G, 1)."""
    n = valid.sum().clamp(min=1).to(ratio.dtype)
    vf = valid.to(ratio.dtype)
    # A token is clipped when the clipped branch is the one min() picked and it differs from rho*A.
    clipped = ((ratio < 1.0 - clip_eps) & (adv < 0)) | ((ratio > 1.0 + clip_eps) & (adv > 0))
    neg_inf = torch.full_like(ratio, float("-inf"))
    pos_inf = torch.full_like(ratio, float("inf"))
    return {
        "kl_mean": (kl * vf).sum() / n,
        "clip_frac": (clipped & valid).to(ratio.dtype).sum() / n,
        "ratio_mean": (ratio * vf).sum() / n,
        "ratio_max": torch.where(valid, ratio, neg_inf).max(),
        "ratio_min": torch.where(valid, ratio, pos_inf).min(),
        "surrogate_mean": (surrogate * vf).sum() / n,
        "tokens": valid.sum().to(ratio.dtype),
    }


def merge_stats(per_group: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Combine `policy_loss` stats of several groups: means over groups, except `ratio_max` and
    `ratio_min` (max/min over groups) and `tokens` (summed)."""
    reducers = {"ratio_max": torch.max, "ratio_min": torch.min, "tokens": torch.sum}
    return {
        key: reducers.get(key, torch.mean)(torch.stack([s[key] for s in per_group]))
        for key in per_group[0]
    }


def batch_loss(
    groups: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]],
    clip_eps: float = 0.2,
    beta: float = 0.001,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Mean of `policy_loss` over the groups of a mini-batch (each group weighs the same).

    groups: list of (logp, old_logp, ref_logp, advantages, mask) with each group's own (G_k, T_k).
    Returns (loss: (), stats merged by `merge_stats`).
    """
    if not groups:
        raise ValueError("batch_loss needs at least one group")
    results = [policy_loss(*group, clip_eps=clip_eps, beta=beta) for group in groups]
    loss = torch.stack([loss for loss, _ in results]).mean()
    return loss, merge_stats([stats for _, stats in results])
