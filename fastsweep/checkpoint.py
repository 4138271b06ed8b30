"""One-file checkpoints of :class:`fastsweep.nn.OmniMVSNet`: everything ``eval`` and ``predict``
need (the network's keyword arguments, the rig, the weights), plus what ``train --resume`` needs
(optimiser state, step, the run's config and seeds).

A checkpoint is a ``torch.save`` of plain containers and tensors only, so it loads with
``torch.load(weights_only=True)`` (no pickled classes, no code run on load)::

    {"format": "fastsweep-checkpoint/1",
     "model": net.config,          # JSON-able kwargs: OmniMVSNet(rig, **model) rebuilds the net
     "rig": net.rig.to_dict(),     # every camera model and pose, min_depth (Rig.from_dict)
     "state_dict": {...},          # weights, on the CPU
     "optimizer": {...} | None,    # optimizer.state_dict()
     "step": int,                  # optimiser steps taken
     "extra": {...},               # train config, seeds, measures (plain containers)
     "versions": {"fastsweep", "torch", "python"}}
"""

from __future__ import annotations

import os
import platform

import torch

from .cameras import Rig

__all__ = ["FORMAT", "save_checkpoint", "load_checkpoint", "load_model", "check_architecture", "unwrap", "plain"]

FORMAT = "fastsweep-checkpoint/1"

def unwrap(net: torch.nn.Module) -> torch.nn.Module:
    """The network inside a DDP (``.module``) or ``torch.compile`` (``._orig_mod``) wrapper."""
    while True:
        if isinstance(net, torch.nn.parallel.DistributedDataParallel):
            net = net.module
        elif hasattr(net, "_orig_mod"):
            net = net._orig_mod
        else:
            return net


def plain(value, where: str = "value"):
    """``value`` as what ``torch.load(weights_only=True)`` reads back: dicts, lists, tuples,
    str, int, float, bool, None and tensors. Subclasses that would pickle as their own class
    (``numpy.float64``, ``torch.torch_version.TorchVersion``, ``pathlib.Path``) become the plain
    type; anything else raises ``TypeError`` naming the key."""
    import pathlib

    if isinstance(value, torch.Tensor) or value is None or type(value) in (str, int, float, bool):
        return value
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"{where}: key {k!r} must be a str or int")
            out[str(k) if isinstance(k, str) else int(k)] = plain(v, f"{where}[{k!r}]")
        return out
    if isinstance(value, (list, tuple)):
        items = [plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
        return items if type(value) is list else tuple(items)
    if isinstance(value, (str, pathlib.PurePath)):
        return str(value)
    if hasattr(value, "dtype") and getattr(value, "shape", None) == () and hasattr(value, "item"):
        return value.item()  # numpy scalars
    if isinstance(value, bool):
        return bool(value)
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value)
    raise TypeError(f"{where}: {type(value).__name__} is not a plain container or tensor "
                    "(checkpoints must load with torch.load(weights_only=True))")


def _versions() -> dict:
    from . import __version__

    return {"fastsweep": str(__version__), "torch": str(torch.__version__), "python": platform.python_version()}


def save_checkpoint(path, net: torch.nn.Module, optimizer: torch.optim.Optimizer | None = None,
                    step: int = 0, extra: dict | None = None) -> str:
    """Write ``net`` (an ``OmniMVSNet``, possibly wrapped in DDP / ``torch.compile``) to ``path``.

    The file is written beside ``path`` and renamed into place, so a run killed mid-write never
    leaves a truncated checkpoint behind. Returns ``path``.
    """
    net = unwrap(net)
    for attr in ("config", "rig"):
        if not hasattr(net, attr):
            raise TypeError(f"net: {type(net).__name__} has no .{attr} (expected a fastsweep.nn.OmniMVSNet)")
    ckpt = {
        "format": FORMAT,
        "model": plain(dict(net.config), "net.config"),
        "rig": plain(net.rig.to_dict(), "net.rig"),
        "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "optimizer": plain(optimizer.state_dict(), "optimizer") if optimizer is not None else None,
        "step": int(step),
        "extra": plain(dict(extra) if extra is not None else {}, "extra"),
        "versions": _versions(),
    }
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    if os.path.isdir(path):
        raise IsADirectoryError(f"{path}: is a folder, cannot write a checkpoint there")
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        torch.save(ckpt, tmp)
        os.replace(tmp, path)
    except BaseException:  # a full disk, a folder in the way, an interrupt: leave no partial file
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def load_checkpoint(path, map_location="cpu") -> dict:
    """The checkpoint dict of :func:`save_checkpoint` (loaded with ``weights_only=True``)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: checkpoint not found")
    import pickle
    import warnings

    try:
        with warnings.catch_warnings():  # torch's warning about a foreign pickle protocol
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:
        raise ValueError(f"{path}: not a fastsweep checkpoint (a pickle of objects other than tensors and plain "
                         "containers)") from None
    except Exception:  # noqa: BLE001 - truncated, text, anything torch.load cannot read: one answer
        raise ValueError(f"{path}: not a fastsweep checkpoint (truncated, or not a file written by torch.save)") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path}: not a fastsweep checkpoint (format {got!r}, expected {FORMAT!r})")
    for key in ("model", "rig", "state_dict", "step"):
        if key not in ckpt:
            raise ValueError(f"{path}: checkpoint has no {key!r} entry")
    check_architecture(ckpt, path)
    return ckpt


def check_architecture(ckpt: dict, path="checkpoint") -> None:
    """``ValueError`` (one line, naming ``path``) unless ``ckpt["model"]["arch"]`` is the network
    layout this fastsweep builds (:data:`fastsweep.nn.ARCH_VERSION`); checkpoints written before
    the layout had a version (fastsweep <= 0.1.0, the three-level hourglass) have none."""
    from .nn.network import ARCH_VERSION

    model = ckpt.get("model") if isinstance(ckpt, dict) else None
    arch = model.get("arch", 1) if isinstance(model, dict) else None
    if arch != ARCH_VERSION:
        wrote = (ckpt.get("versions") or {}).get("fastsweep", "an older fastsweep") if isinstance(ckpt, dict) else "?"
        raise ValueError(f"{path}: a checkpoint of network layout {arch} (written by fastsweep {wrote}); this fastsweep "
                         f"builds layout {ARCH_VERSION} (OmniMVS's five-level hourglass with the transfer convolution), "
                         "so its weights cannot load: retrain it with `fastsweep train`, or load it with the "
                         "fastsweep that wrote it")


def load_model(path, map_location="cpu", ops: str | None = None):
    """Rebuild the network of a checkpoint: ``(net, ckpt)``, ``net`` in eval mode on
    ``map_location`` (a device) with the saved weights. ``ops`` overrides the saved op choice
    (e.g. ``"reference"`` to run a CUDA-trained model through the pure-PyTorch ops)."""
    from .nn import OmniMVSNet

    ckpt = load_checkpoint(path, map_location="cpu")
    config = dict(ckpt["model"])
    if ops is not None:
        config["ops"] = ops
    net = OmniMVSNet(Rig.from_dict(ckpt["rig"]), **config)
    net.load_state_dict(ckpt["state_dict"])
    if isinstance(map_location, (str, torch.device)):
        net = net.to(map_location)
    net.eval()
    return net, ckpt
