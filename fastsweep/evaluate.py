"""The evaluation loop: the paper's measures of any predictor on batches with ground truth
(what ``fastsweep eval``, ``train``'s validation and a user's own loop share).

Measures (SPEC §3, paper §IV), per frame over its valid pixels, then averaged over frames as
both of the paper's tables are:

* Table II, index errors ``ε = 100/D·|d̂ − d*|``: ``mae``, ``rms``, and ``over1`` / ``over3`` /
  ``over5``, the share (%) of pixels with ε > 1, 3, 5 (the OmniMVS measures);
* Table I, the AUC of each confidence map (τ = 1; pixels ranked by decreasing confidence;
  lower is better): ``auc_gamma_1e-6`` (γ₁,₁₀⁻⁶ = ĉ·p̂^1e−6), ``auc_gamma_1e-3``, ``auc_c`` (ĉ),
  ``auc_p`` (p̂), ``auc_h`` (ĥ, ranked by −ĥ: low entropy = confident), ``opt_auc`` (a perfect
  ranking), ``auc_random`` (100·ε, a random ranking), ``outlier_ratio`` (ε in %);
* normal angle errors in degrees (when the frames have ground-truth normals; the paper shows
  normals only as pictures, these are the measures of the surface-normal literature):
  ``head_normal_*`` for the network's normal head, ``plane_fit_normal_*`` for the 11×11 plane
  fit of the predicted index map (the paper's baseline, and the only normals of a network
  without a head or of the classical sweep): ``mean``, ``median``, ``rmse``, ``under11.25``,
  ``under22.5``, ``under30`` (% of pixels), ``coverage`` (% of valid pixels where the normal is
  defined).

One loop, :func:`evaluate`, serves every method: it takes a ``predict_fn(batch)`` returning
``(B, H, W)`` maps ``index``, ``confidence``, ``entropy``, ``prob_at_index`` (and ``normals``
``(B, 3, H, W)`` or None). :func:`evaluate_network` and :func:`evaluate_classical` wrap it with
the predictors of :mod:`fastsweep.inference` and :mod:`fastsweep.classical`.
"""

from __future__ import annotations

import math
import time
from typing import Callable, Iterable, Optional

import torch

from . import metrics
from .checkpoint import unwrap
from .classical import classical_predictor
from .geometry import normals_from_index_plane_fit
from .inference import network_predictor
from .types import Prediction

__all__ = ["Prediction", "frame_measures", "evaluate", "evaluate_network", "evaluate_classical", "format_table",
           "json_safe", "INDEX_KEYS", "AUC_KEYS", "NORMAL_KEYS"]

INDEX_KEYS = ("mae", "rms", "over1", "over3", "over5")
AUC_KEYS = ("auc_gamma_1e-6", "auc_gamma_1e-3", "auc_c", "auc_p", "auc_h", "opt_auc", "auc_random", "outlier_ratio")
NORMAL_KEYS = ("mean", "median", "rmse", "under11.25", "under22.5", "under30", "coverage")


def frame_measures(index, confidence, entropy, prob_at_index, gt_index, valid, num_indices: int, *,
                   normals=None, gt_normals=None, min_depth: Optional[float] = None, phi_max_deg: float = 45.0,
                   plane_fit_window: int = 11, tau: float = 1.0) -> dict:
    """The measures of one frame: maps ``(H, W)``, ``normals``/``gt_normals`` ``(3, H, W)``.

    ``plane_fit_normal_*`` need ``min_depth`` (the index's hypotheses) and ``gt_normals``;
    ``head_normal_*`` need ``normals`` and ``gt_normals``. Returns a flat dict of floats.
    """
    index, gt_index = index.float(), gt_index.float()
    valid = valid.to(torch.bool) & torch.isfinite(gt_index)
    row = metrics.index_errors(index, gt_index, valid, num_indices)
    err = metrics.percent_error(index, gt_index, num_indices)
    conf, prob = confidence.float(), prob_at_index.float()
    maps = {
        "auc_gamma_1e-6": metrics.combined_confidence(conf, prob, 1.0, 1e-6),
        "auc_gamma_1e-3": metrics.combined_confidence(conf, prob, 1.0, 1e-3),
        "auc_c": conf,
        "auc_p": prob,
        "auc_h": -entropy.float(),
    }
    for k, m in maps.items():
        row[k] = metrics.auc(m, err, valid, tau=tau)
    if int(valid.sum()):
        eps = metrics.outlier_ratio(err, valid, tau=tau)
        row["opt_auc"], row["auc_random"], row["outlier_ratio"] = metrics.opt_auc(eps), 100.0 * eps, 100.0 * eps
    else:
        row["opt_auc"] = row["auc_random"] = row["outlier_ratio"] = float("nan")
    if gt_normals is not None:
        if normals is not None:
            e = metrics.normal_errors(normals[None].float(), gt_normals[None].float(), valid[None])
            row.update({f"head_normal_{k}": v for k, v in e.items()})
        if min_depth is not None:
            n = normals_from_index_plane_fit(index[None], num_indices, min_depth, phi_max_deg=phi_max_deg,
                                             window=plane_fit_window)
            e = metrics.normal_errors(n, gt_normals[None].float(), valid[None])
            row.update({f"plane_fit_normal_{k}": v for k, v in e.items()})
    return row


def _mean_over_frames(rows: list) -> dict:
    keys = list(dict.fromkeys(k for r in rows for k in r if k != "name"))
    out = {}
    for k in keys:
        vals = [r[k] for r in rows if k in r and math.isfinite(r[k])]
        out[k] = float(sum(vals) / len(vals)) if vals else float("nan")
    return out


def _sync(t: torch.Tensor):
    if t.device.type == "cuda":
        torch.cuda.synchronize(t.device)


def evaluate(predict_fn: Callable[[dict], Prediction], batches: Iterable[dict], num_indices: int, *,
             min_depth: Optional[float] = None, phi_max_deg: float = 45.0, plane_fit_window: int = 11,
             tau: float = 1.0, progress: Optional[Callable[[int], None]] = None) -> dict:
    """The evaluation loop: every method goes through it.

    Args:
        predict_fn: ``batch -> Prediction`` (or anything with those attributes, e.g. an
            ``OmniMVSOutput``): ``(B, H, W)`` maps, ``normals (B, 3, H, W)`` or None.
        batches: batch dicts (:mod:`fastsweep.data`) with ``gt_index (B, H, W)``, ``valid (B, H,
            W)`` and, optionally, ``gt_normals (B, 3, H, W)``.
        num_indices: D of the index maps.
        min_depth, phi_max_deg: the index's geometry, for the plane-fit normals (None: no
            plane fit).
        progress: called with the number of frames done after each batch.

    Returns:
        ``{"measures": {key: mean over frames}, "frames": [{"name", key: value}],
        "num_frames": int, "seconds_per_frame": float}``: the predictor's time alone (not the
        measures'), the first batch left out as a warm-up when there are more. A frame whose
        value of a key is NaN (no valid pixel) is left out of that key's mean.
    """
    rows, seconds, timed = [], 0.0, 0
    for i, batch in enumerate(batches):
        if batch.get("gt_index") is None or batch.get("valid") is None:
            raise ValueError("batches: evaluation needs ground truth (gt_index and valid); "
                             f"frames {batch.get('names')} have none")
        t0 = time.perf_counter()
        pred = predict_fn(batch)
        _sync(pred.index)
        if i == 0:
            first = (time.perf_counter() - t0, pred.index.shape[0])
        else:
            seconds += time.perf_counter() - t0
            timed += pred.index.shape[0]
        gt, valid, gtn = batch["gt_index"], batch["valid"], batch.get("gt_normals")
        normals = getattr(pred, "normals", None)
        names = batch.get("names") or [f"frame-{len(rows) + b}" for b in range(pred.index.shape[0])]
        for b in range(pred.index.shape[0]):
            dev = pred.index.device
            row = frame_measures(pred.index[b], pred.confidence[b], pred.entropy[b], pred.prob_at_index[b],
                                 gt[b].to(dev), valid[b].to(dev), num_indices,
                                 normals=None if normals is None else normals[b],
                                 gt_normals=None if gtn is None else gtn[b].to(dev), min_depth=min_depth,
                                 phi_max_deg=phi_max_deg, plane_fit_window=plane_fit_window, tau=tau)
            rows.append({"name": str(names[b]), **row})
        if progress is not None:
            progress(len(rows))
    if not rows:
        raise ValueError("batches: no frames to evaluate")
    if not timed:
        seconds, timed = first
    return {"measures": _mean_over_frames(rows), "frames": rows, "num_frames": len(rows),
            "seconds_per_frame": seconds / timed}


# ---- the two methods ------------------------------------------------------------------------------


def evaluate_network(net, batches: Iterable[dict], *, amp: str = "none", normals: Optional[bool] = None,
                     plane_fit: bool = True, tau: float = 1.0, progress=None) -> dict:
    """:func:`evaluate` of an ``OmniMVSNet`` (or its DDP / compiled wrapper) on ``batches``.

    The network runs in eval mode under ``torch.no_grad`` (its mode is restored afterwards) on
    its own device; batches may live anywhere. ``num_indices``, ``min_depth`` and
    ``phi_max_deg`` come from the network. ``plane_fit=False`` skips the plane-fit normals
    (their eigen-solves cost more than the rest of the measures).
    """
    model = unwrap(net)
    was_training = model.training
    model.eval()
    try:
        return evaluate(network_predictor(model, normals, amp), batches, model.num_indices,
                        min_depth=model.min_depth if plane_fit else None, phi_max_deg=model.phi_max_deg, tau=tau,
                        progress=progress)
    finally:
        model.train(was_training)


def evaluate_classical(rig, batches: Iterable[dict], size, num_indices: int, *, min_depth: Optional[float] = None,
                       phi_max_deg: float = 45.0, stride: Optional[int] = None, device=None, plane_fit: bool = True,
                       tau: float = 1.0, progress=None) -> dict:
    """:func:`evaluate` of the classical sweep (:func:`fastsweep.classical.classical_predictor`)
    on ``batches`` (same output as :func:`evaluate_network`)."""
    md = rig.min_depth if min_depth is None else min_depth
    return evaluate(classical_predictor(rig, size, num_indices, md, phi_max_deg, stride, device), batches,
                    num_indices, min_depth=md if plane_fit else None, phi_max_deg=phi_max_deg, tau=tau,
                    progress=progress)


# ---- the table ------------------------------------------------------------------------------------


def _fmt(v, width: int, digits: int) -> str:
    return f"{'-':>{width}}" if v is None or not math.isfinite(v) else f"{v:{width}.{digits}f}"


def format_table(results: dict) -> str:
    """The measures of ``{method name: evaluate(...) result}`` as text tables: index errors
    (Table II), the AUC of each confidence map (Table I) and, when present, normal errors."""
    name_w = max([16] + [len(n) for n in results])
    lines = []
    n_frames = {r["num_frames"] for r in results.values()}
    lines.append(f"index error, % of the index range (Table II; mean over {'/'.join(map(str, sorted(n_frames)))} "
                 "frames; lower is better)")
    lines.append(f"  {'method':<{name_w}} {'MAE':>7} {'RMS':>7} {'>1%':>7} {'>3%':>7} {'>5%':>7} {'s/frame':>8}")
    for name, r in results.items():
        m = r["measures"]
        lines.append(f"  {name:<{name_w}} " + " ".join(_fmt(m.get(k), 7, 2) for k in INDEX_KEYS)
                     + f" {_fmt(r['seconds_per_frame'], 8, 3)}")
    lines.append("")
    lines.append("AUC of each confidence map (Table I; tau = 1; mean over frames; lower is better; "
                 "OptAUC = perfect ranking, random = 100*eps)")
    heads = ("g(1,1e-6)", "g(1,1e-3)", "c_hat", "p_hat", "h_hat", "OptAUC", "random")
    lines.append(f"  {'method':<{name_w}} " + " ".join(f"{h:>9}" for h in heads))
    for name, r in results.items():
        m = r["measures"]
        lines.append(f"  {name:<{name_w}} " + " ".join(_fmt(m.get(k), 9, 3) for k in AUC_KEYS[:-1]))
    normal_rows = []
    for name, r in results.items():
        m = r["measures"]
        for prefix, label in (("head_normal_", "normal head"), ("plane_fit_normal_", "11x11 plane fit")):
            if f"{prefix}mean" in m:
                normal_rows.append((name, label, [m.get(prefix + k) for k in NORMAL_KEYS]))
    if normal_rows:
        lines.append("")
        lines.append("normal angle error, degrees (mean over frames; <t: % of pixels within t degrees; "
                     "coverage: % of valid pixels with a normal)")
        heads = ("mean", "median", "rmse", "<11.25", "<22.5", "<30", "coverage")
        lines.append(f"  {'method':<{name_w}} {'normals':<15} " + " ".join(f"{h:>8}" for h in heads))
        for name, label, vals in normal_rows:
            lines.append(f"  {name:<{name_w}} {label:<15} " + " ".join(_fmt(v, 8, 2) for v in vals))
    return "\n".join(lines)


# ---- JSON ----------------------------------------------------------------------------------------


def json_safe(value):
    """NaN and infinities as JSON null (strict JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value
