"""Helpers to check a kernel against its reference (used by the tests and the GPU check).

The tolerance rule (flash-attention's, DEVELOPERS.md), applied element by element: a kernel's
error against the float64 reference is at most about twice the error the reference itself makes
in the same dtype *at that element* (or at that pixel, see ``dims``), plus a few float32 units
relative to the element's own scale. A bound taken over the whole tensor lets one extreme pixel
(logits at 1e4, say) excuse any error at every ordinary pixel; this one does not.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch

__all__ = ["max_err", "tolerance_check", "tolerance_report", "REL_FLOOR"]

# 16 float32 units: the online rescaling and reduction-order differences of a float32 kernel
# against a float32 reference stay well inside it (measured under the interpreter: <= 4 units),
# while a 1e-4 relative error at one pixel exceeds it 50-fold (tests/test_testing.py).
REL_FLOOR = 16 * 2.0 ** -23


def _abs_err(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    # equal values (±inf == ±inf included) are no error; inf where one is infinite and the other not
    return torch.where(a == b, torch.zeros_like(a), (a - b).abs())


def max_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """Max |a − b| where b is not NaN (inf == inf counts as no error); inf if the NaN patterns differ."""
    a, b = a.detach().double(), b.detach().double()
    if not torch.equal(torch.isnan(a), torch.isnan(b)):
        return math.inf
    m = ~torch.isnan(b)
    if not m.any():
        return 0.0
    return float(_abs_err(a[m], b[m]).max())


def _reduce(t: torch.Tensor, dims: Optional[Sequence[int]]) -> torch.Tensor:
    if not dims or t.ndim == 0:
        return t
    return t.amax(dim=tuple(dims), keepdim=True).expand_as(t)


def tolerance_report(out, ref_same_dtype, ref64, *, dims: Optional[Sequence[int]] = None,
                     rel_floor: float = REL_FLOOR, floor: float = 1.0) -> dict:
    """The numbers behind :func:`tolerance_check`, without raising.

    Returns ``{"ok", "nan_ok", "max_err", "worst_ratio", "worst_index", "worst_err", "worst_bound",
    "worst_ref_err"}``: ``worst_ratio`` is the largest ``err / bound`` (ok means <= 1).
    """
    a = out.detach().double()
    r = ref_same_dtype.detach().double().to(a.device)
    r64 = ref64.detach().double().to(a.device)
    if a.shape != r64.shape or r.shape != r64.shape:
        raise ValueError(f"shapes differ: out {tuple(a.shape)}, ref_same_dtype {tuple(r.shape)}, "
                         f"ref64 {tuple(r64.shape)}")
    nan64 = torch.isnan(r64)
    rep = {"nan_ok": torch.equal(torch.isnan(a), nan64), "nan_out": int(torch.isnan(a).sum()),
           "nan_ref": int(nan64.sum())}
    err = torch.where(nan64, torch.zeros_like(a), _abs_err(a, r64))
    err = torch.where(torch.isnan(err), torch.full_like(err, math.inf), err)  # NaN out where ref64 is not
    # the same-dtype reference's own error; where it is not finite (NaN, overflow) it excuses nothing
    e_ref = torch.where(nan64, torch.zeros_like(r), _abs_err(r, r64))
    e_ref = torch.where(torch.isfinite(e_ref), e_ref, torch.zeros_like(e_ref))
    mag = torch.where(torch.isfinite(r64), r64.abs(), torch.zeros_like(r64))
    scale = _reduce(mag, dims).clamp(min=floor)
    bound = 2 * _reduce(e_ref, dims) + torch.finfo(out.dtype).eps * mag + rel_floor * scale
    ratio = err / bound
    rep["max_err"] = float(err.max()) if err.numel() else 0.0
    if ratio.numel():
        worst = int(torch.argmax(ratio))
        idx = tuple(int(i) for i in torch.unravel_index(torch.tensor(worst), ratio.shape))
        rep.update(worst_ratio=float(ratio.flatten()[worst]), worst_index=idx,
                   worst_err=float(err.flatten()[worst]), worst_bound=float(bound.flatten()[worst]),
                   worst_ref_err=float(e_ref.flatten()[worst]), worst_value=float(r64.flatten()[worst]),
                   worst_out=float(a.flatten()[worst]))
    else:
        rep["worst_ratio"] = 0.0
    rep["ok"] = rep["nan_ok"] and rep["worst_ratio"] <= 1.0
    return rep


def tolerance_check(name, out, ref_same_dtype, ref64, rel_floor: float = REL_FLOOR, *,
                    dims: Optional[Sequence[int]] = None, floor: float = 1.0) -> float:
    """Assert the kernel's output is as close to the float64 reference as the rule allows.

    Element by element, with ``e_ref = |ref_same_dtype − ref64|`` and ``s = max(|ref64|, floor)``::

        |out − ref64| <= 2·e_ref + eps(out.dtype)·|ref64| + rel_floor·s

    twice the same-dtype reference's own error at that element, plus one unit in the last place
    of the output's dtype (float16/bfloat16 dV: two roundings of one float32 value may land on
    neighbouring values), plus ``rel_floor`` (16 float32 units) of the element's own scale.

    ``dims`` makes the rule per pixel instead: ``e_ref`` and ``s`` are the largest over those
    dimensions (e.g. ``dims=(1,)`` for dV ``(B, D, H, W)``: a pixel's D gradients share its
    reference error and scale, so a tiny ``P_k`` far from the peak is judged at the pixel's scale).
    ``floor`` is the smallest scale (1: these ops' outputs are O(1) quantities; pass 0 for a
    purely relative rule).

    NaN must appear exactly where ``ref64`` has NaN; ±inf equal to ``ref64`` is no error, ±inf
    elsewhere fails. Where the same-dtype reference is itself NaN or infinitely off, it excuses
    nothing. Returns the largest error.
    """
    rep = tolerance_report(out, ref_same_dtype, ref64, dims=dims, rel_floor=rel_floor, floor=floor)
    if not rep["nan_ok"]:
        raise AssertionError(f"{name}: NaN pattern differs from the reference "
                             f"({rep['nan_out']} vs {rep['nan_ref']} NaN)")
    if not rep["ok"]:
        raise AssertionError(f"{name}: error {rep['worst_err']:.3e} > bound {rep['worst_bound']:.3e} at "
                             f"{rep['worst_index']} (out {rep['worst_out']:.8g}, float64 reference "
                             f"{rep['worst_value']:.8g}, same-dtype reference's error {rep['worst_ref_err']:.3e})")
    return rep["max_err"]
