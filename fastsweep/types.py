"""Result types shared by the public ops, their references and the predictors of the commands."""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch


class SoftArgmaxOutput(NamedTuple):
    """Per-pixel outputs of :func:`fastsweep.softargmax_confidence`, each ``(B, H, W)`` float32
    (float64 for float64 input).

    ``index`` d̂ = Σ d·P_d, ``expectation`` v̂ = Σ V_d·P_d, ``confidence`` ĉ = σ(λ_v·v̂),
    ``entropy`` ĥ = −Σ P_d log P_d = ℓ − v̂, ``prob_at_index`` p̂ = P at d̂ (linear between ⌊d̂⌋
    and ⌈d̂⌉), ``logsumexp`` ℓ = log Σ exp V_d. ``prob_at_index`` and ``logsumexp`` are measures:
    they carry no gradient. A pixel with no finite distribution is NaN in every field (ℓ = −inf
    where every hypothesis is −inf, NaN where a response is +inf or NaN).
    """

    index: torch.Tensor
    expectation: torch.Tensor
    confidence: torch.Tensor
    entropy: torch.Tensor
    prob_at_index: torch.Tensor
    logsumexp: torch.Tensor


class Prediction(NamedTuple):
    """What a predictor (``batch -> Prediction``, the input of :func:`fastsweep.evaluate.evaluate`)
    returns: ``index``, ``confidence``, ``entropy``, ``prob_at_index`` ``(B, H, W)`` float32 and
    ``normals`` ``(B, 3, H, W)`` float32 unit vectors in the rig frame, or None."""

    index: torch.Tensor
    confidence: torch.Tensor
    entropy: torch.Tensor
    prob_at_index: torch.Tensor
    normals: Optional[torch.Tensor] = None
