"""Validation during training: the evaluation loop of ``fastsweep eval`` on the held-out
batches (:func:`fastsweep.evaluate.evaluate_network`, under the same protocol: the paper's,
``"omnimvs"``, by default), reduced to the measures the training log keeps."""

from __future__ import annotations

from ..evaluate import evaluate_network

__all__ = ["VALIDATION_KEYS", "validate", "describe"]

# training-log key -> fastsweep.evaluate measure
VALIDATION_KEYS = {"mae": "mae", "rms": "rms", "over1": "over1", "over3": "over3", "over5": "over5",
                   "auc_conf": "auc_c", "opt_auc": "opt_auc", "normal_deg": "head_normal_mean"}


def validate(net, batches, amp: str = "none", protocol="omnimvs") -> dict:
    """The paper's measures of ``net`` on ``batches`` (:func:`fastsweep.evaluate.evaluate_network`:
    eval mode, no gradients, the network's mode restored; pooled over frames as ``protocol``
    says, RMS = √(mean MSE) under the default): MAE, RMS, > 1/3/5 % of the index error
    (Table II), the AUC of ĉ and its OptAUC (Table I), and the head's mean normal angle in degrees
    when the network has one. Batches of an OmniMVS-format dataset are measured from their
    ground-truth inverse depth under the protocol, synthetic ones from their index and valid
    mask (:func:`fastsweep.evaluate.frame_ground_truth`). ``{}`` without batches."""
    batches = list(batches)
    if not batches:
        return {}
    m = evaluate_network(net, batches, amp=amp, plane_fit=False, protocol=protocol)["measures"]
    return {k: m[v] for k, v in VALIDATION_KEYS.items() if v in m}


def describe(measures: dict) -> str:
    """The measures of :func:`validate` in one line, for a person (``MAE 2.52  RMS 4.93 ...``)."""
    shown = (("MAE", "mae", ".2f"), ("RMS", "rms", ".2f"), (">1%", "over1", ".1f"), (">3%", "over3", ".1f"),
             (">5%", "over5", ".1f"), ("AUC c_hat", "auc_conf", ".1f"), ("OptAUC", "opt_auc", ".1f"),
             ("normals (deg)", "normal_deg", ".1f"))
    return "  ".join(f"{label} {measures[k]:{fmt}}" for label, k, fmt in shown
                     if isinstance(measures.get(k), (int, float))) or "no measures"
