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

__all__ = ["FORMAT", "save_checkpoint", "read_torch_file", "as_checkpoint", "load_checkpoint", "load_model",
           "model_from_checkpoint", "check_architecture", "learnt_keys", "load_learnt", "nonfinite_learnt", "unwrap",
           "plain"]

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


def read_torch_file(path, map_location="cpu"):
    """What ``torch.load(path, weights_only=True)`` reads (plain containers and tensors only: no
    code runs), tensors on ``map_location``; ``FileNotFoundError`` / ``ValueError`` naming ``path`` when it is
    missing or not such a file."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: checkpoint not found")
    import pickle
    import warnings

    try:
        with warnings.catch_warnings():  # torch's warning about a foreign pickle protocol
            warnings.simplefilter("ignore")
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:
        raise ValueError(f"{path}: not a fastsweep checkpoint (a pickle of objects other than tensors and plain "
                         "containers)") from None
    except Exception:  # noqa: BLE001 - truncated, text, anything torch.load cannot read: one answer
        raise ValueError(f"{path}: not a fastsweep checkpoint (truncated, or not a file written by torch.save)") from None


def as_checkpoint(obj, path="checkpoint") -> dict:
    """``obj`` (what :func:`read_torch_file` read from ``path``) checked as a checkpoint of
    :func:`save_checkpoint`: its format, its entries, its network layout; ``ValueError`` naming
    ``path`` otherwise."""
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        got = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise ValueError(f"{path}: not a fastsweep checkpoint (format {got!r}, expected {FORMAT!r})")
    for key in ("model", "rig", "state_dict", "step"):
        if key not in obj:
            raise ValueError(f"{path}: checkpoint has no {key!r} entry")
    check_architecture(obj, path)
    _as_written(obj["model"], path)
    return obj


# What networks did before their config recorded it (fastsweep 0.1.0 up to issue 26): pixel-centre
# sampling, the B·K images' pooled BatchNorm, the float grey mean, for both variants.
_BEFORE_CONVENTIONS = {"feature_pixels": "centre", "per_camera_bn": False, "grey": "mean"}


def _as_written(model: dict, path) -> None:
    """Fill, in a checkpoint's network config written before the sampling convention, per-camera
    BatchNorm and grey conversion were recorded, the behaviour its network had: without this an
    older ``variant="omnimvs"`` checkpoint would load with OmniMVS's conventions (the variant's
    defaults now) and sample other pixels than it was trained on. Such a ``transfer=False``
    network was trained on half-resolution rows that drifted by up to one output row from its
    decoder's (fixed since): it loads as it is now, with a warning."""
    if not isinstance(model, dict) or "feature_pixels" in model:
        return
    for key, value in _BEFORE_CONVENTIONS.items():
        model.setdefault(key, value)
    if model.get("transfer") is False:
        import warnings

        warnings.warn(f"{os.fspath(path)}: a transfer=False network written before its half-resolution sweep "
                      "sampled the output's rows 2y (its rows drifted by up to one output row): it now runs "
                      "aligned, which is not quite what it was trained on; retrain it to use it as it is",
                      stacklevel=3)


def load_checkpoint(path, map_location="cpu") -> dict:
    """The checkpoint dict of :func:`save_checkpoint` (loaded with ``weights_only=True``)."""
    return as_checkpoint(read_torch_file(path, map_location), os.fspath(path))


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


def model_from_checkpoint(ckpt: dict, map_location="cpu", ops: str | None = None, path="checkpoint"):
    """The ``OmniMVSNet`` of a checkpoint dict, in eval mode on ``map_location`` (a device) with
    its weights; ``ops`` overrides the saved op choice. Weights that do not fit the network its
    config builds are refused in one line naming ``path``."""
    from .nn import OmniMVSNet

    config = dict(ckpt["model"])
    if ops is not None:
        config["ops"] = ops
    net = OmniMVSNet(Rig.from_dict(ckpt["rig"]), **config)
    load_learnt(net, ckpt["state_dict"], path, strict=True)
    if isinstance(map_location, (str, torch.device)):
        net = net.to(map_location)
    net.eval()
    return net


def load_model(path, map_location="cpu", ops: str | None = None):
    """Rebuild the network of a checkpoint: ``(net, ckpt)``, ``net`` in eval mode on
    ``map_location`` (a device) with the saved weights. ``ops`` overrides the saved op choice
    (e.g. ``"reference"`` to run a CUDA-trained model through the pure-PyTorch ops)."""
    ckpt = load_checkpoint(path)
    return model_from_checkpoint(ckpt, map_location, ops, os.fspath(path)), ckpt


# ---- what a network has learnt ------------------------------------------------------------------


def learnt_keys(net: torch.nn.Module) -> set:
    """The state-dict names of what ``net`` learnt: its parameters and its BatchNorm statistics.
    The rest of its state (the sweep's cameras and inverse depths) is derived from the rig and
    the hypotheses, and is rebuilt, never copied, when weights move to another rig."""
    net = unwrap(net)
    keys = {n for n, _ in net.named_parameters()}
    for mn, m in net.named_modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            keys |= {f"{mn}.{bn}" if mn else bn for bn, _ in m.named_buffers(recurse=False)}
    return keys


def load_learnt(net: torch.nn.Module, state: dict, what="weights", strict: bool = False,
                fresh_ok: tuple = ()) -> list:
    """Copy what ``net`` learns (:func:`learnt_keys`) from ``state`` into ``net`` (in place).

    ``strict``: ``state`` must hold ``net``'s whole state dict, no more (a checkpoint of this
    very network). Otherwise only the learnt tensors are copied, tensors ``net`` does not have
    are ignored, and a learnt tensor ``state`` lacks is refused unless its name starts with one
    of ``fresh_ok`` (it then keeps its initial value). Returns the names left at their initial
    value. A tensor of another shape, or a missing one, is refused in one line naming ``what``.
    """
    net = unwrap(net)
    own = net.state_dict()
    want = set(own) if strict else learnt_keys(net)
    missing = sorted(k for k in want - set(state) if not k.startswith(tuple(fresh_ok)))
    extra = sorted(set(state) - set(own)) if strict else []
    if missing or extra:
        def few(keys):
            return f"{keys[:3]}" + (f" and {len(keys) - 3} more" if len(keys) > 3 else "")

        why = ([f"no {few(missing)}"] if missing else []) + ([f"unknown {few(extra)}"] if extra else [])
        raise ValueError(f"{what}: its weights do not fit the network ({'; '.join(why)})")
    for k in sorted(want & set(state)):
        if tuple(state[k].shape) != tuple(own[k].shape):
            raise ValueError(f"{what}: its weights do not fit the network ({k}: shape {tuple(state[k].shape)}, "
                             f"the network's {tuple(own[k].shape)})")
    net.load_state_dict({k: v for k, v in state.items() if k in want}, strict=strict)
    return sorted(want - set(state))


def nonfinite_learnt(net: torch.nn.Module):
    """The name of the first learnt tensor of ``net`` that holds a NaN or an infinity, else None.
    One device sync, whatever the number of tensors (the per-tensor answers are stacked)."""
    net = unwrap(net)
    keys = learnt_keys(net)
    tensors = [(n, t) for n, t in net.state_dict(keep_vars=False).items() if n in keys and t.is_floating_point()]
    if not tensors:
        return None
    ok = torch.stack([torch.isfinite(t).all() for _, t in tensors])
    if bool(ok.all()):
        return None
    return tensors[int((~ok).nonzero()[0])][0]
