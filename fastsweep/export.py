"""Writing predictions to files: float arrays (``.npy`` or float32 TIFF), PLY point clouds of the
confident pixels, and ``predict``'s per-frame folder (PNGs from :mod:`fastsweep.pictures`)."""

from __future__ import annotations

import os
from typing import Optional

import numpy as np
import torch

from .geometry import equirect_rays
from .pictures import colourise, frame_panels

__all__ = ["point_cloud", "write_ply", "write_frame"]


def point_cloud(inverse_depth: torch.Tensor, keep: torch.Tensor, colours: torch.Tensor,
                phi_max_deg: float = 45.0):
    """Points ``(N, 3)`` float32 (metres, rig frame) and colours ``(N, 3)`` uint8 of the pixels
    in ``keep (H, W)`` bool with ``inverse_depth (H, W)`` > 0; ``colours (3, H, W)`` in [0, 1]."""
    H, W = inverse_depth.shape
    q = inverse_depth.double()
    keep = keep & (q > 0)
    rays = equirect_rays(H, W, phi_max_deg, device=q.device)
    pts = (rays[keep] / q[keep][:, None]).float()
    col = (colours.permute(1, 2, 0)[keep].clamp(0, 1) * 255).round().to(torch.uint8)
    return pts.cpu().numpy(), col.cpu().numpy()


def write_ply(path: str, points: np.ndarray, colours: np.ndarray, binary: bool = True,
              comments=()) -> str:
    """A PLY point cloud: ``points (N, 3)`` float32 ``x y z``, ``colours (N, 3)`` uint8
    ``red green blue``; binary little-endian or ASCII."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    colours = np.asarray(colours, np.uint8).reshape(-1, 3)
    if len(points) != len(colours):
        raise ValueError(f"colours: expected {len(points)} rows like points, got {len(colours)}")
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    header += [f"comment {c}" for c in comments]
    header += [f"element vertex {len(points)}", "property float x", "property float y", "property float z",
               "property uchar red", "property uchar green", "property uchar blue", "end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            rec = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                                ("r", "u1"), ("g", "u1"), ("b", "u1")])
            rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
            rec["r"], rec["g"], rec["b"] = colours[:, 0], colours[:, 1], colours[:, 2]
            fh.write(rec.tobytes())
        else:
            for p, c in zip(points, colours):
                fh.write(f"{p[0]:.6g} {p[1]:.6g} {p[2]:.6g} {c[0]} {c[1]} {c[2]}\n".encode("ascii"))
    return path


def _save_array(folder: str, name: str, arr: np.ndarray, tiff: bool) -> str:
    """``arr`` ``(H, W)`` or ``(H, W, 3)`` as ``<name>.npy`` or an uncompressed float32
    ``<name>.tiff``, its channels in ``arr``'s order in either file."""
    import cv2

    if tiff:
        path = os.path.join(folder, f"{name}.tiff")
        # OpenCV takes 3 channels for BGR and stores them as RGB: reversed here, the file holds
        # arr's own order (normals x, y, z, as normals.npy), which readers that swap nothing see
        data = np.ascontiguousarray(arr[..., ::-1] if arr.ndim == 3 else arr, np.float32)
        # libtiff's COMPRESSION_NONE (1): any TIFF reader opens it; float maps barely compress
        if not cv2.imwrite(path, data, [cv2.IMWRITE_TIFF_COMPRESSION, 1]):
            raise OSError(f"{path}: could not write the TIFF")
    else:
        path = os.path.join(folder, f"{name}.npy")
        np.save(path, np.ascontiguousarray(arr, np.float32))
    return path


def write_frame(folder: str, pred: dict, panorama: torch.Tensor, *, q_max: float,
                min_confidence: float = 0.5, max_depth: Optional[float] = None, tiff: bool = False,
                ply: bool = True, ply_colour: str = "image", binary_ply: bool = True,
                phi_max_deg: float = 45.0) -> dict:
    """Write one frame's PNGs (:func:`fastsweep.pictures.frame_panels`), arrays and point cloud
    into ``folder``: ``pred`` is :func:`fastsweep.inference.predict_frame`'s dict, ``panorama``
    ``(3, H, W)`` in [0, 1]. Returns ``{"files": [...], "points": N}``."""
    import cv2

    if ply_colour not in ("image", "depth"):
        raise ValueError(f"ply_colour: expected 'image' or 'depth', got {ply_colour!r}")
    os.makedirs(folder, exist_ok=True)
    files = []
    inv = pred["inverse_depth"].cpu().numpy()
    conf = pred["confidence"].cpu().numpy()
    normals = pred["normals"].permute(1, 2, 0).cpu().numpy()
    for name, img in frame_panels(pred, panorama, q_max, phi_max_deg=phi_max_deg).items():
        path = os.path.join(folder, name)
        if not cv2.imwrite(path, img):
            raise OSError(f"{path}: could not write the PNG")
        files.append(path)
    files.append(_save_array(folder, "inverse_depth", inv, tiff))
    files.append(_save_array(folder, "confidence", conf, tiff))
    files.append(_save_array(folder, "normals", normals, tiff))
    n_points = 0
    if ply:
        q = pred["inverse_depth"]
        keep = pred["confidence"] >= min_confidence
        if max_depth is not None:
            keep = keep & (q >= 1.0 / max_depth)
        if ply_colour == "image":
            colours = panorama
        else:
            bgr = colourise(inv, 0.0, q_max, cv2.COLORMAP_MAGMA)
            colours = torch.from_numpy(bgr[..., ::-1].copy()).permute(2, 0, 1).float() / 255
        pts, col = point_cloud(q, keep.to(q.device), colours.to(q.device), phi_max_deg)
        path = write_ply(os.path.join(folder, "points.ply"), pts, col, binary=binary_ply,
                         comments=["fastsweep predict: rig frame (x right, y down, z forward), metres",
                                   f"confidence >= {min_confidence:g}"
                                   + (f", depth <= {max_depth:g} m" if max_depth is not None else "")])
        files.append(path)
        n_points = len(pts)
    return {"files": files, "points": n_points}
