"""The evaluation loop: the paper's measures of any predictor on batches with ground truth
(what ``fastsweep eval``, ``train``'s validation and a user's own loop share), under an
evaluation protocol (:mod:`fastsweep.protocol`; ``protocol="omnimvs"``, the paper's and
OmniMVS's, by default).

Measures (SPEC §3, paper §IV), per frame over its counted pixels (the protocol's valid GT
pixels whose prediction is finite), then pooled over frames as the protocol says (the paper's:
means, RMS = √(mean MSE)):

* Table II, index errors ``ε = 100/D·|d̂ − d*|``: ``mae``, ``mse``, ``rms``, and ``over1`` /
  ``over3`` / ``over5``, the share (%) of pixels with ε > 1, 3, 5 (the OmniMVS measures);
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
  defined);
* counts: ``valid_pixels`` (counted) and ``nonfinite_pixels`` (valid GT pixels dropped for a NaN
  or infinite prediction), per frame and summed.

A frame with no counted pixel (say, all predictions NaN) reports NaN measures and is left out of
the pooled measures explicitly: the result names it (``excluded_frames``) and counts the frames
that were pooled (``num_frames_measured``).

One loop, :func:`evaluate`, serves every method: it takes a ``predict_fn(batch)`` returning
``(B, H, W)`` maps ``index``, ``confidence``, ``entropy``, ``prob_at_index`` (and ``normals``
``(B, 3, H, W)`` or None). :func:`evaluate_network` and :func:`evaluate_classical` wrap it with
the predictors of :mod:`fastsweep.inference` and :mod:`fastsweep.classical`; :func:`overall`
pools the results of several datasets into the paper's Overall column; :func:`paper_tables`
holds the paper's Tables I–II (``fastsweep/paper_tables.json``).
"""

from __future__ import annotations

import json
import math
import time
from typing import Callable, Iterable, Optional

import torch

from . import metrics
from .checkpoint import unwrap
from .classical import classical_predictor
from .geometry import normals_from_index_plane_fit
from .inference import network_predictor
from .protocol import COUNT_KEYS, PROTOCOLS, Protocol, resolve_protocol
from .types import Prediction

__all__ = ["Prediction", "Protocol", "PROTOCOLS", "frame_measures", "frame_ground_truth", "evaluate",
           "evaluate_network", "evaluate_classical", "overall", "paper_tables", "paper_rows", "format_table",
           "format_paper_tables", "json_safe", "INDEX_KEYS", "AUC_KEYS", "NORMAL_KEYS"]

INDEX_KEYS = ("mae", "rms", "over1", "over3", "over5")
AUC_KEYS = ("auc_gamma_1e-6", "auc_gamma_1e-3", "auc_c", "auc_p", "auc_h", "opt_auc", "auc_random", "outlier_ratio")
NORMAL_KEYS = ("mean", "median", "rmse", "under11.25", "under22.5", "under30", "coverage")


def frame_measures(index, confidence, entropy, prob_at_index, gt_index, valid, num_indices: int, *,
                   normals=None, gt_normals=None, min_depth: Optional[float] = None, phi_max_deg: float = 45.0,
                   plane_fit_window: int = 11, tau: float = 1.0) -> dict:
    """The measures of one frame: maps ``(H, W)``, ``normals``/``gt_normals`` ``(3, H, W)``;
    ``valid`` the GT pixels that count (e.g. from :func:`frame_ground_truth`).

    Pixels where the prediction (``index``) is not finite are dropped from ``valid`` and
    counted (``nonfinite_pixels``); with none left every index and AUC measure is NaN.
    ``plane_fit_normal_*`` need ``min_depth`` (the index's hypotheses) and ``gt_normals``;
    ``head_normal_*`` need ``normals`` and ``gt_normals``. Returns a flat dict of floats (ints
    for the counts).
    """
    # errors in float64: a float32 GT index (ulp 8e-6 near D = 96) would move ε by 1e-5 %
    index, gt_index = index.float(), gt_index.double()
    valid = valid.to(torch.bool) & torch.isfinite(gt_index)
    row = metrics.index_errors(index, gt_index, valid, num_indices)
    err = metrics.percent_error(index.double(), gt_index, num_indices)
    counted = valid & torch.isfinite(err)
    conf, prob = confidence.float(), prob_at_index.float()
    maps = {
        "auc_gamma_1e-6": metrics.combined_confidence(conf, prob, 1.0, 1e-6),
        "auc_gamma_1e-3": metrics.combined_confidence(conf, prob, 1.0, 1e-3),
        "auc_c": conf,
        "auc_p": prob,
        "auc_h": -entropy.float(),
    }
    for k, m in maps.items():
        row[k] = metrics.auc(m, err, counted, tau=tau)
    if row["valid_pixels"]:
        eps = metrics.outlier_ratio(err, counted, tau=tau)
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


def frame_ground_truth(batch: dict, size, num_indices: int, protocol="omnimvs", min_depth: Optional[float] = None,
                       phi_max_deg: float = 45.0):
    """``(gt_index, valid)`` ``(B, H, W)`` (float64, bool; on the CPU) of a batch under
    ``protocol``, for predictions of ``size = (H, W)``.

    A batch with ``gt_inverse_depth`` ``(B, g_h, g_w)`` (1/m, as read; :class:`fastsweep.data.
    OmniMVSDataset` gives it) is measured from it alone: the protocol fits it to the output
    (a taller map centre-cropped), maps it to indices (``q_max = 1/min_depth``: ``min_depth``
    is needed) and decides every pixel; the batch's own ``gt_index``/``valid`` are not used.
    Otherwise (synthetic scenes) ``gt_index``/``valid`` ``(B, H, W)`` are taken, under the
    protocol's index rule (:meth:`fastsweep.protocol.Protocol.index_rule`).
    """
    proto = resolve_protocol(protocol)
    H, W = int(size[0]), int(size[1])
    inv = batch.get("gt_inverse_depth")
    if inv is not None:
        if min_depth is None:
            raise ValueError("min_depth: the batch's gt_inverse_depth is mapped to indices with q_max = 1/min_depth; "
                             "pass the index's min_depth")
        names = batch.get("names") or [None] * inv.shape[0]
        inv = inv.detach().cpu().double().numpy()
        out = [proto.ground_truth(inv[b], (H, W), num_indices, min_depth, phi_max_deg,
                                  where=f"gt_inverse_depth of {names[b] or f'frame {b}'}") for b in range(inv.shape[0])]
        return torch.stack([g for g, _ in out]), torch.stack([v for _, v in out])
    gt, valid = batch.get("gt_index"), batch.get("valid")
    if gt is None or valid is None:
        raise ValueError("batches: evaluation needs ground truth (gt_inverse_depth, or gt_index and valid); "
                         f"frames {batch.get('names')} have none")
    if tuple(gt.shape[-2:]) != (H, W) or tuple(valid.shape) != tuple(gt.shape):
        raise ValueError(f"batches: gt_index {tuple(gt.shape)} and valid {tuple(valid.shape)} must be (B, {H}, {W}), "
                         "the predictions' size")
    gt, valid = gt.detach().cpu().double(), valid.detach().cpu()
    return gt, proto.index_rule(gt, valid, num_indices)


def _sync(t: torch.Tensor):
    if t.device.type == "cuda":
        torch.cuda.synchronize(t.device)


def _pool_frames(proto: Protocol, rows: list) -> tuple:
    """(pooled measures, names of the frames left out): frames with no counted pixel are out."""
    kept = [r for r in rows if r.get("valid_pixels", 0) > 0]
    excluded = [r["name"] for r in rows if r.get("valid_pixels", 0) == 0]
    pooled = proto.pool(({k: v for k, v in r.items() if k != "name"}, 1.0) for r in kept)
    for k in COUNT_KEYS:  # the dropped pixels of excluded frames count too
        pooled[k] = int(sum(r.get(k, 0) for r in rows))
    if not kept:
        keys = dict.fromkeys(k for r in rows for k in r if k not in ("name",) + COUNT_KEYS)
        pooled.update({k: float("nan") for k in keys})
    return pooled, excluded


def evaluate(predict_fn: Callable[[dict], Prediction], batches: Iterable[dict], num_indices: int, *,
             protocol="omnimvs", min_depth: Optional[float] = None, plane_fit: bool = True,
             phi_max_deg: float = 45.0, plane_fit_window: int = 11, tau: float = 1.0,
             progress: Optional[Callable[[int], None]] = None) -> dict:
    """The evaluation loop: every method goes through it.

    Args:
        predict_fn: ``batch -> Prediction`` (or anything with those attributes, e.g. an
            ``OmniMVSOutput``): ``(B, H, W)`` maps, ``normals (B, 3, H, W)`` or None.
        batches: batch dicts (:mod:`fastsweep.data`) with ``gt_inverse_depth (B, g_h, g_w)``
            or ``gt_index``/``valid (B, H, W)`` (:func:`frame_ground_truth` says which is used)
            and, optionally, ``gt_normals (B, 3, H, W)``.
        num_indices: D of the index maps.
        protocol: a :class:`fastsweep.protocol.Protocol` or its name (``"omnimvs"``, the
            paper's; ``"fastsweep"``, the earlier rule).
        min_depth: the index's nearest depth (``q_max = 1/min_depth``): maps
            ``gt_inverse_depth`` to indices, and gives the plane-fit normals their geometry
            (None: no plane fit; batches must then carry ``gt_index``).
        plane_fit: compute the plane-fit normals (with ``min_depth``).
        phi_max_deg: the output's half-height in degrees.
        progress: called with the number of frames done after each batch.

    Returns:
        ``{"measures": {key: pooled}, "frames": [{"name", key: value}], "num_frames": int,
        "num_frames_measured": int, "excluded_frames": [name], "nonfinite_pixels": int,
        "protocol": {...}, "seconds_per_frame": float}``: measures pooled over the measured
        frames as the protocol says; the time is the predictor's alone (not the measures'),
        the first batch left out as a warm-up when there are more.
    """
    proto = resolve_protocol(protocol)
    rows, seconds, timed = [], 0.0, 0
    for i, batch in enumerate(batches):
        if batch.get("gt_inverse_depth") is None and (batch.get("gt_index") is None or batch.get("valid") is None):
            raise ValueError("batches: evaluation needs ground truth (gt_inverse_depth, or gt_index and valid); "
                             f"frames {batch.get('names')} have none")
        t0 = time.perf_counter()
        pred = predict_fn(batch)
        _sync(pred.index)
        if i == 0:
            first = (time.perf_counter() - t0, pred.index.shape[0])
        else:
            seconds += time.perf_counter() - t0
            timed += pred.index.shape[0]
        dev = pred.index.device
        gt, valid = frame_ground_truth(batch, pred.index.shape[-2:], num_indices, proto, min_depth, phi_max_deg)
        gtn = batch.get("gt_normals")
        normals = getattr(pred, "normals", None)
        names = batch.get("names") or [f"frame-{len(rows) + b}" for b in range(pred.index.shape[0])]
        for b in range(pred.index.shape[0]):
            row = frame_measures(pred.index[b], pred.confidence[b], pred.entropy[b], pred.prob_at_index[b],
                                 gt[b].to(dev), valid[b].to(dev), num_indices,
                                 normals=None if normals is None else normals[b],
                                 gt_normals=None if gtn is None else gtn[b].to(dev),
                                 min_depth=min_depth if plane_fit else None,
                                 phi_max_deg=phi_max_deg, plane_fit_window=plane_fit_window, tau=tau)
            rows.append({"name": str(names[b]), **row})
        if progress is not None:
            progress(len(rows))
    if not rows:
        raise ValueError("batches: no frames to evaluate")
    if not timed:
        seconds, timed = first
    measures, excluded = _pool_frames(proto, rows)
    return {"measures": measures, "frames": rows, "num_frames": len(rows),
            "num_frames_measured": len(rows) - len(excluded), "excluded_frames": excluded,
            "nonfinite_pixels": measures["nonfinite_pixels"], "protocol": proto.to_dict(),
            "seconds_per_frame": seconds / timed}


def overall(results: dict, protocol=None) -> dict:
    """The Overall column of ``{dataset name: evaluate() result}``: every measure pooled over
    the datasets weighted by their measured frames (``num_frames_measured``, else
    ``num_frames``), RMS as the protocol pools it (the paper's: √(frame-weighted mean MSE),
    taking ``rms²`` where a result gives no ``mse``) — the same as pooling all their frames at
    once.

    ``protocol``: default the results' own (they must agree), else ``"omnimvs"``. A result needs
    only ``{"measures": {...}, "num_frames": n}`` (e.g. the paper's per-dataset numbers).
    Returns ``{"measures", "num_frames", "num_frames_measured", "datasets"}``.
    """
    if not results:
        raise ValueError("results: expected at least one dataset's evaluate() result")
    if protocol is None:
        names = {(r.get("protocol") or {}).get("name", "omnimvs") for r in results.values()}
        if len(names) > 1:
            raise ValueError(f"results: measured under different protocols {sorted(names)}; pass protocol=")
        saved = [r.get("protocol") for r in results.values() if r.get("protocol")]
        protocol = Protocol(**saved[0]) if saved else "omnimvs"
    proto = resolve_protocol(protocol)
    items = []
    for name, r in results.items():
        n = r.get("num_frames_measured", r.get("num_frames"))
        if n is None:
            raise ValueError(f"results[{name!r}]: no num_frames")
        items.append((r["measures"], n))
    return {"measures": proto.pool((m, n) for m, n in items if n > 0),
            "num_frames": int(sum(r.get("num_frames", 0) for r in results.values())),
            "num_frames_measured": int(sum(n for _, n in items)), "datasets": list(results)}


# ---- the paper's tables ---------------------------------------------------------------------------

_PAPER = None


def paper_tables() -> dict:
    """The paper's Tables I and II (``fastsweep/paper_tables.json``: every value with the table
    and row it comes from)."""
    global _PAPER
    if _PAPER is None:
        from importlib import resources

        _PAPER = json.loads(resources.files("fastsweep").joinpath("paper_tables.json").read_text())
    return _PAPER


def paper_rows(base_channels: int, loss: Optional[str], fine_tuned: bool = False) -> dict:
    """The paper's rows for one configuration: ``{"table_ii": row or None, "table_i":
    {dataset: row}}`` (Table II rows by C and loss, never fine-tuned; Table I rows by dataset,
    C and fine-tuning — the paper does not say which loss its Table I networks used)."""
    t = paper_tables()
    t2 = [r for r in t["table_ii"]["rows"] if r["C"] == base_channels and r["loss"] == loss
          and r["fine_tuned"] == bool(fine_tuned)]
    t1 = {r["dataset"]: r for r in t["table_i"]["rows"] if r["C"] == base_channels
          and r["fine_tuned"] == bool(fine_tuned)}
    return {"table_ii": t2[0] if t2 else None, "table_i": t1}


# ---- the two methods ------------------------------------------------------------------------------


def evaluate_network(net, batches: Iterable[dict], *, amp: str = "none", normals: Optional[bool] = None,
                     plane_fit: bool = True, tau: float = 1.0, protocol="omnimvs", progress=None) -> dict:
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
        return evaluate(network_predictor(model, normals, amp), batches, model.num_indices, protocol=protocol,
                        min_depth=model.min_depth, plane_fit=plane_fit, phi_max_deg=model.phi_max_deg, tau=tau,
                        progress=progress)
    finally:
        model.train(was_training)


def evaluate_classical(rig, batches: Iterable[dict], size, num_indices: int, *, min_depth: Optional[float] = None,
                       phi_max_deg: float = 45.0, stride: Optional[int] = None, device=None, plane_fit: bool = True,
                       tau: float = 1.0, protocol="omnimvs", progress=None) -> dict:
    """:func:`evaluate` of the classical sweep (:func:`fastsweep.classical.classical_predictor`)
    on ``batches`` (same output as :func:`evaluate_network`)."""
    md = rig.min_depth if min_depth is None else min_depth
    return evaluate(classical_predictor(rig, size, num_indices, md, phi_max_deg, stride, device), batches,
                    num_indices, protocol=protocol, min_depth=md, plane_fit=plane_fit, phi_max_deg=phi_max_deg,
                    tau=tau, progress=progress)


# ---- the table ------------------------------------------------------------------------------------


def _fmt(v, width: int, digits: int) -> str:
    return f"{'-':>{width}}" if v is None or not math.isfinite(v) else f"{v:{width}.{digits}f}"


def format_table(results: dict) -> str:
    """The measures of ``{method name: evaluate(...) result}`` as text tables: index errors
    (Table II), the AUC of each confidence map (Table I) and, when present, normal errors."""
    name_w = max([16] + [len(n) for n in results])
    lines = []
    n_frames = {r.get("num_frames_measured", r["num_frames"]) for r in results.values()}
    pooled = {(r.get("protocol") or {}).get("pooling", "mse") for r in results.values()}
    rms = "RMS = sqrt(mean MSE)" if pooled == {"mse"} else "RMS = mean of the frames' RMS" if pooled == {"mean"} \
        else "RMS pooled as each protocol says"
    lines.append(f"index error, % of the index range (Table II; mean over {'/'.join(map(str, sorted(n_frames)))} "
                 f"frames, {rms}; lower is better)")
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
    notes = _notes(results)
    if notes:
        lines.append("")
        lines.extend(notes)
    return "\n".join(lines)


def _notes(results: dict) -> list:
    """One line per method that dropped pixels or left frames out of its means."""
    out = []
    for name, r in results.items():
        bad, excluded = r.get("nonfinite_pixels", 0), r.get("excluded_frames") or []
        if bad or excluded:
            what = [f"{bad} valid pixels with a NaN/inf prediction dropped"] if bad else []
            if excluded:
                shown = ", ".join(excluded[:5]) + (", ..." if len(excluded) > 5 else "")
                what.append(f"{len(excluded)} of {r['num_frames']} frames with no counted pixel left out of the means "
                            f"(their measures are NaN: {shown})")
            out.append(f"note: {name}: " + "; ".join(what))
    return out


def _paper_label(row: dict) -> str:
    return f"paper ({row['table']}, {row['row']})"


def format_paper_tables(datasets: dict, overall_results: Optional[dict] = None, paper: Optional[dict] = None) -> str:
    """The paper's layout of ``{dataset name: {method name: evaluate() result}}``: Table II
    (MAE and RMS per dataset, then the frame-weighted Overall) and Table I (the AUC of each
    confidence map and OptAUC, per dataset). ``overall_results``: ``{method: overall()}``
    (default: computed). ``paper``: :func:`paper_rows` of the configuration, printed beside
    the measured rows ("-" where the paper has no number)."""
    methods = list(dict.fromkeys(m for res in datasets.values() for m in res))
    if overall_results is None:
        overall_results = {m: overall({d: res[m] for d, res in datasets.items() if m in res}) for m in methods}
    t2 = (paper or {}).get("table_ii")
    t1 = (paper or {}).get("table_i") or {}
    labels = methods + ([_paper_label(t2)] if t2 else [])
    name_w = max([16] + [len(n) for n in labels])
    cols = list(datasets) + ["Overall"]
    col_w = max([15] + [len(c) + 2 for c in cols])
    lines = ["Table II layout: index error, % of the index range (MAE and RMS per dataset; Overall frame-weighted, "
             "RMS = sqrt(frame-weighted mean MSE); lower is better)"]
    lines.append(f"  {'':<{name_w}} " + "".join(f"{c:>{col_w}}" for c in cols))
    lines.append(f"  {'':<{name_w}} " + "".join(f"{'MAE':>{col_w - 8}}{'RMS':>8}" for _ in cols))

    def cells(values):
        return "".join(f"{_fmt(a, col_w - 8, 2)}{_fmt(b, 8, 2)}" for a, b in values)

    for m in methods:
        vals = [((datasets[d].get(m) or {}).get("measures", {}).get("mae"),
                 (datasets[d].get(m) or {}).get("measures", {}).get("rms")) for d in datasets]
        o = overall_results[m]["measures"]
        lines.append(f"  {m:<{name_w}} " + cells(vals + [(o.get("mae"), o.get("rms"))]))
    if t2:
        vals = [((t2.get(d.lower()) or {}).get("mae"), (t2.get(d.lower()) or {}).get("rms")) for d in datasets]
        o = t2["overall"] if set(d.lower() for d in datasets) == set(paper_tables()["datasets"]) else {}
        lines.append(f"  {_paper_label(t2):<{name_w}} " + cells(vals + [(o.get("mae"), o.get("rms"))]))
    frames = [max((r.get("num_frames_measured", r["num_frames"]) for r in datasets[d].values()), default=0)
              for d in datasets]
    lines.append(f"  {'frames':<{name_w}} " + "".join(f"{n:>{col_w}d}" for n in frames + [sum(frames)]))
    if paper is not None and not t2:
        lines.append("  (the paper's Table II has no row for this configuration)")

    heads = ("g(1,1e-6)", "g(1,1e-3)", "c_hat", "p_hat", "h_hat", "OptAUC")
    keys = AUC_KEYS[:6]
    row_labels = methods + [_paper_label(r) for r in t1.values()]
    lw = max([16] + [len(n) for n in row_labels])
    dw = max([10] + [len(d) + 1 for d in cols])
    lines += ["", "Table I layout: AUC of each confidence map per dataset (tau = 1; mean over frames; lower is better; "
              "OptAUC = a perfect ranking)"]
    lines.append(f"  {'dataset':<{dw}} {'method':<{lw}} " + " ".join(f"{h:>9}" for h in heads))
    for d in cols:
        first = True
        for m in methods:
            r = overall_results[m] if d == "Overall" else datasets[d].get(m)
            if r is None:
                continue
            lines.append(f"  {d if first else '':<{dw}} {m:<{lw}} "
                         + " ".join(_fmt(r["measures"].get(k), 9, 3) for k in keys))
            first = False
        p1 = t1.get(d.lower()) if d != "Overall" else None
        if p1:
            lines.append(f"  {'':<{dw}} {_paper_label(p1):<{lw}} " + " ".join(_fmt(p1.get(k), 9, 3) for k in keys))
    if paper is not None and not t1:
        lines.append("  (the paper's Table I has no rows for this configuration)")
    notes = [n for d, res in datasets.items() for n in _notes({f"{m} on {d}": r for m, r in res.items()})]
    if notes:
        lines += [""] + notes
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
