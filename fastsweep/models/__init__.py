"""Shipped models: small networks trained by the project, each with the recipe that made it and
the measures it reaches (torchvision's weights pattern: see what a model is before using it).

A model is two files in this folder: ``<name>.pt``, a fastsweep checkpoint without optimiser
state (loads with ``torch.load(weights_only=True)``), and ``<name>.json``, its metadata::

    {"name", "description", "file": "<name>.pt", "sha256", "bytes", "step",
     "model": {OmniMVSNet keyword arguments}, "rig": "what the rig is",
     "recipe": {"command": "fastsweep train ...", "train_config": {...}},
     "measures": {method: {"measures": {...}, "num_frames", ...}}  (fastsweep eval's results),
     "measured_on": "what the measures were taken on", "versions": {...}, "created": "YYYY-MM-DD"}

Use::

    from fastsweep.models import load_pretrained, model_info
    net = load_pretrained()                      # the default model, eval mode, on the CPU
    print(model_info().recipe["command"], model_info().measures)

and on the command line ``fastsweep predict omnimvs_c4_synthetic --data DIR`` (a shipped name
works wherever a checkpoint path does, and so does a file of OmniMVS's released weights:
:func:`fastsweep.inference.read_weights`). ``python -m fastsweep.models package CKPT --name N
--command "..." --eval eval.json`` installs a trained checkpoint here with its metadata.

OmniMVS's own released weights (hyu-cvlab/omnimvs-pytorch) run through fastsweep's ops as the
``variant="omnimvs"`` network, as they were trained (that variant's sampling convention, BatchNorm
and grey input are OmniMVS's by default): :func:`convert_omnimvs` renames their tensors,
:func:`omnimvs_config` reads C and the input channels from them.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import sys
from dataclasses import dataclass, field

__all__ = ["DEFAULT", "ModelInfo", "list_models", "model_info", "weights_path", "load_pretrained",
           "resolve_checkpoint", "eval_measures", "read_eval_report", "package", "main", "convert_omnimvs",
           "omnimvs_config", "is_omnimvs_state"]

DEFAULT = "omnimvs_c4_synthetic"
FOLDER = os.path.dirname(os.path.abspath(__file__))


@dataclass(frozen=True)
class ModelInfo:
    """The metadata of a shipped model (``<name>.json``); ``meta`` is the whole file."""

    name: str
    description: str
    file: str
    sha256: str | None
    recipe: dict = field(default_factory=dict)
    measures: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    folder: str = FOLDER

    @property
    def path(self) -> str:
        """The weights file."""
        return os.path.join(self.folder, self.file)

    @property
    def installed(self) -> bool:
        return os.path.isfile(self.path)

    def __repr__(self) -> str:
        """The recipe and the headline measures, a few lines (``meta`` has everything)."""
        lines = [f"{self.name}: {self.description}", f"  recipe: {self.recipe.get('command', '?')}"]
        for method, res in self.measures.items():
            m = res.get("measures", res) if isinstance(res, dict) else {}
            keys = [("MAE", "mae"), ("RMS", "rms"), (">1%", "over1"), ("AUC c_hat", "auc_c"),
                    ("normals (head, mean deg)", "head_normal_mean")]
            text = ", ".join(f"{label} {m[k]:.2f}" for label, k in keys if isinstance(m.get(k), (int, float)))
            per = res.get("datasets") if isinstance(res, dict) else None
            if isinstance(per, dict) and per:  # several datasets: the headline is their Overall
                method = f"{method} (Overall of {', '.join(per)})"
            if text:
                lines.append(f"  {method}: {text}")
        if self.meta.get("measured_on"):
            lines.append(f"  measured on: {self.meta['measured_on']}")
        return "\n".join(lines)

    __str__ = __repr__


def list_models(folder: str = FOLDER) -> list:
    """Names of the models whose metadata is in ``folder`` (weights installed or not)."""
    return sorted(n[:-5] for n in os.listdir(folder) if n.endswith(".json")) if os.path.isdir(folder) else []


def model_info(name: str = DEFAULT, folder: str = FOLDER) -> ModelInfo:
    """The metadata of shipped model ``name``; ``FileNotFoundError`` naming the file and the
    models that exist when it is absent."""
    meta_path = os.path.join(folder, f"{name}.json")
    if not os.path.isfile(meta_path):
        have = list_models(folder)
        # the model's name first: the metadata path is the package's inside, not what was typed
        where = "" if os.path.abspath(folder) == FOLDER else f" in {folder}"
        raise FileNotFoundError(
            f"no shipped model {name!r}{where} "
            + (f"(shipped models: {', '.join(have)})" if have else "(no model is installed in fastsweep/models/ yet: "
               "train one with `fastsweep train` and install it with `python -m fastsweep.models package`)"))
    with open(meta_path) as fh:
        meta = json.load(fh)
    for key in ("name", "file"):
        if key not in meta:
            raise ValueError(f"{meta_path}: metadata has no {key!r} entry")
    return ModelInfo(name=meta["name"], description=meta.get("description", ""), file=meta["file"],
                     sha256=meta.get("sha256"), recipe=meta.get("recipe") or {}, measures=meta.get("measures") or {},
                     meta=meta, folder=folder)


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def weights_path(name: str = DEFAULT, check_hash: bool = True, folder: str = FOLDER) -> str:
    """The weights file of shipped model ``name``, checked against its metadata's sha256.

    ``FileNotFoundError`` when the metadata or the weights are missing, ``ValueError`` when the
    file's hash differs from the metadata's (a truncated or replaced file).
    """
    info = model_info(name, folder)
    if not info.installed:
        raise FileNotFoundError(f"{info.path}: the weights of shipped model {name!r} are not installed (the "
                                f"metadata {name}.json is there, the weights file is not; reinstall fastsweep or "
                                "put the file back)")
    if check_hash and info.sha256:
        got = _sha256(info.path)
        if got != info.sha256:
            raise ValueError(f"{info.path}: sha256 {got} differs from the metadata's {info.sha256} "
                             "(truncated or replaced weights)")
    return info.path


def load_pretrained(name: str = DEFAULT, map_location="cpu", ops: str | None = None, check_hash: bool = True,
                    folder: str = FOLDER):
    """The shipped model ``name`` as an ``OmniMVSNet`` in eval mode on ``map_location``, for its
    own rig (``net.rig``; :func:`fastsweep.predict.bind_network` rebinds it to another).
    ``ops`` overrides the saved op choice. Its metadata: :func:`model_info`."""
    from ..checkpoint import load_model

    net, _ = load_model(weights_path(name, check_hash, folder), map_location=map_location, ops=ops)
    return net


def resolve_checkpoint(spec: str, folder: str = FOLDER) -> str:
    """A checkpoint path as the commands take it: an existing file, else the name of a shipped
    model (its checked weights file); ``FileNotFoundError`` naming both when it is neither."""
    spec = os.fspath(spec)
    if os.path.isfile(spec):
        return spec
    if os.sep not in spec and "/" not in spec and not spec.endswith((".pt", ".pth")):
        return weights_path(spec, folder=folder)
    raise FileNotFoundError(f"{spec}: checkpoint not found (and not the name of a shipped model: "
                            f"{', '.join(list_models(folder)) or 'none installed'})")


def _headline(result: dict) -> dict:
    """One method's ``evaluate()`` / ``overall()`` result without its per-frame rows."""
    return {k: v for k, v in result.items() if k != "frames"}


def _is_method_table(table) -> bool:
    return isinstance(table, dict) and bool(table) and all(
        isinstance(r, dict) and isinstance(r.get("measures"), dict) for r in table.values())


def eval_measures(report: dict, where: str = "eval_results") -> tuple:
    """``(measures, measured_on)`` of a ``fastsweep eval --out`` report for a model's metadata.

    ``measures`` is ``{method: {"measures": {...}, "num_frames", ...}}`` without per-frame rows:
    of one source, its results; of several datasets, each method's Overall (the frame-weighted
    pooling the report holds) with ``"datasets": {name: {"measures", "num_frames", ...,
    "source"}}`` beside it. A plain ``{method: result}`` dict is taken as it is. ``measured_on``
    is the report's source(s), or None. Anything else raises ``ValueError`` naming ``where``.
    """
    expected = ("expected a `fastsweep eval --out` report: 'results' (one source) or 'overall' and 'datasets' "
                "(several), each method with its 'measures'")
    if not isinstance(report, dict):
        raise ValueError(f"{where}: {expected}, got a JSON {type(report).__name__}")
    if "results" in report:
        if not _is_method_table(report["results"]):
            raise ValueError(f"{where}: 'results': {expected}")
        return {m: _headline(r) for m, r in report["results"].items()}, report.get("source")
    if "overall" in report or "datasets" in report:
        overall, datasets = report.get("overall"), report.get("datasets")
        if not (_is_method_table(overall) and isinstance(datasets, dict) and datasets
                and all(isinstance(d, dict) and _is_method_table(d.get("results")) for d in datasets.values())):
            raise ValueError(f"{where}: 'overall' / 'datasets': {expected}")
        measures = {}
        for method, total in overall.items():
            per = {name: dict(_headline(d["results"][method]), source=d.get("source"))
                   for name, d in datasets.items() if method in d["results"]}
            measures[method] = dict(_headline(total), datasets=per)
        sources = "; ".join(f"{name}: {d['source']}" for name, d in datasets.items() if d.get("source"))
        return measures, sources or None
    if _is_method_table(report):
        return {m: _headline(r) for m, r in report.items()}, None
    raise ValueError(f"{where}: {expected}")


def read_eval_report(path: str) -> dict:
    """A ``fastsweep eval --out`` JSON file; ``FileNotFoundError`` / ``ValueError`` naming it
    when it is missing or not JSON."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: eval results not found (a `fastsweep eval --out` JSON file)")
    try:
        with open(path) as fh:
            return json.load(fh)
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not JSON (binary data; expected a `fastsweep eval --out` report)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e.msg} at line {e.lineno}; expected a `fastsweep eval --out` "
                         "report)") from None


def package(checkpoint: str, name: str, *, description: str, command: str, eval_results: dict | str | None = None,
            measured_on: str | None = None, rig: str | None = None, folder: str = FOLDER) -> ModelInfo:
    """Install a trained checkpoint as shipped model ``name``: ``<name>.pt`` (the checkpoint
    without optimiser and RNG state) and ``<name>.json`` (metadata: the recipe ``command`` and
    the training config, the measures of ``eval_results`` — a ``fastsweep eval --out`` JSON
    file or its dict, read by :func:`eval_measures` — the sha256). Returns its
    :class:`ModelInfo`. A report it cannot read is refused, naming it, before anything is
    written."""
    import torch

    from ..checkpoint import load_checkpoint

    measures, source = {}, None
    if eval_results is not None:
        where = os.fspath(eval_results) if isinstance(eval_results, (str, os.PathLike)) else "eval_results"
        report = read_eval_report(where) if isinstance(eval_results, (str, os.PathLike)) else eval_results
        measures, source = eval_measures(report, where)
    ckpt = load_checkpoint(checkpoint)
    ckpt["optimizer"] = None
    extra = dict(ckpt.get("extra") or {})
    extra.pop("rng", None)
    ckpt["extra"] = extra
    os.makedirs(folder, exist_ok=True)
    weights = os.path.join(folder, f"{name}.pt")
    torch.save(ckpt, weights)
    meta = {
        "name": name,
        "description": description,
        "file": f"{name}.pt",
        "sha256": _sha256(weights),
        "bytes": os.path.getsize(weights),
        "step": ckpt.get("step"),
        "model": ckpt["model"],
        "rig": rig or f"{len(ckpt['rig'].get('cameras', []))} cameras (the checkpoint's rig)",
        "recipe": {"command": command, "train_config": extra.get("train_config")},
        "measures": measures,
        "measured_on": measured_on or source,
        "versions": ckpt.get("versions"),
        "created": datetime.date.today().isoformat(),
    }
    with open(os.path.join(folder, f"{name}.json"), "w") as fh:
        json.dump(meta, fh, indent=1)
    return model_info(name, folder)


# ---- OmniMVS's released weights ---------------------------------------------------------------
#
# The official network (module/network.py, "architecture submitted to PAMI") names its tensors
#   feature_layers.layers.{0..17}.{conv,bn}.*        0: 5x5/2; 2j+1, 2j+2: residual block j; 17: last conv
#   spherical_sweep.transfer_conv.conv.{weight,bias} the 3x3/2 transfer convolution
#   cost_computes.fusion.{conv,bn}.*
#   cost_computes.convs.{0..14}.{conv,bn}.*          3k: level k+1's main block; 3k+1, 3k+2: its skip
#   cost_computes.deconv{1..5}.{conv,bn}.*           deconv5 without bn
# (a "module." prefix when it was saved from nn.DataParallel). fastsweep's omnimvs variant holds
# the same tensors, in the same shapes, under the names below.

_BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def _omnimvs_names(C: int, in_channels: int, K: int) -> dict:
    """{official name: (fastsweep name, shape)} of OmniMVS's state dict at C channels."""
    names = {}

    def block(src, dst, shape, bn_dst=None, bn=True):
        # src: official module prefix (its .conv / .bn); dst: fastsweep's conv, bn_dst its BatchNorm
        co = shape[1] if src.startswith("cost_computes.deconv") else shape[0]
        names[f"{src}.conv.weight"] = (f"{dst}.weight", shape)
        names[f"{src}.conv.bias"] = (f"{dst}.bias", (co,))
        if bn:
            for t in _BN:
                names[f"{src}.bn.{t}"] = (f"{bn_dst}.{t}", () if t == "num_batches_tracked" else (co,))

    block("feature_layers.layers.0", "features.stem.0", (C, in_channels, 5, 5), "features.stem.1")
    for i in range(1, 17):
        j, n = (i - 1) // 2, 1 if i % 2 else 2
        block(f"feature_layers.layers.{i}", f"features.blocks.{j}.conv{n}", (C, C, 3, 3), f"features.blocks.{j}.bn{n}")
    block("feature_layers.layers.17", "features.out", (C, C, 3, 3), bn=False)
    block("spherical_sweep.transfer_conv", "transfer", (C, C, 3, 3), bn=False)
    c = [2 * C, 4 * C, 4 * C, 4 * C, 8 * C]
    block("cost_computes.fusion", "hourglass.fusion.conv", (c[0], K * C, 3, 3, 3), "hourglass.fusion.bn")
    for k in range(5):
        cin = c[max(k - 1, 0)]
        for m, (dst, ci) in enumerate(((f"stages.{k}.main", cin), (f"stages.{k}.skip.0", c[k]),
                                       (f"stages.{k}.skip.1", c[k]))):
            block(f"cost_computes.convs.{3 * k + m}", f"hourglass.{dst}.conv", (c[k], ci, 3, 3, 3),
                  f"hourglass.{dst}.bn")
    for i, (ci, co) in enumerate(((c[4], c[3]), (c[3], c[2]), (c[2], c[1]), (c[1], c[0])), 1):
        # transposed convolutions keep (in, out, k, k, k)
        block(f"cost_computes.deconv{i}", f"hourglass.ups.{i - 1}.conv", (ci, co, 3, 3, 3), f"hourglass.ups.{i - 1}.bn")
    block("cost_computes.deconv5", "hourglass.out.conv", (c[0], 1, 3, 3, 3), bn=False)
    return names


def _omnimvs_state(state_dict) -> dict:
    if not isinstance(state_dict, dict):
        raise TypeError(f"state_dict: expected OmniMVS's state dict (or its snapshot with 'net_state_dict'), "
                        f"got {type(state_dict).__name__}")
    if "net_state_dict" in state_dict:  # run_test_omnimvs.py's snapshot: {"CH", "net_state_dict", ...}
        state_dict = state_dict["net_state_dict"]
    return {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state_dict.items()}


def is_omnimvs_state(obj) -> bool:
    """Whether ``obj`` (a loaded ``.pt`` / ``.pth``) is OmniMVS's weights: its state dict (the
    official names, ``module.``-prefixed too) or run_test_omnimvs.py's snapshot ``{"CH",
    "net_state_dict"}`` — not a fastsweep checkpoint (which has a ``"format"``)."""
    if not isinstance(obj, dict) or "format" in obj:
        return False
    sd = obj.get("net_state_dict", obj)
    return isinstance(sd, dict) and any(
        isinstance(k, str) and k.removeprefix("module.").startswith(("feature_layers.", "cost_computes."))
        for k in sd)


def omnimvs_config(state_dict) -> dict:
    """The :class:`~fastsweep.nn.OmniMVSNet` keyword arguments that OmniMVS's weights fix:
    ``{"variant": "omnimvs", "base_channels": C, "in_channels": 1 or 3}``; ``num_indices`` (the
    official default is 192), ``size`` and the rig are the user's."""
    sd = _omnimvs_state(state_dict)
    key = "feature_layers.layers.0.conv.weight"
    if key not in sd or getattr(sd[key], "ndim", 0) != 4:
        raise ValueError(f"state_dict: no {key} (C, 1 or 3, 5, 5): not OmniMVS's network")
    C, cin = int(sd[key].shape[0]), int(sd[key].shape[1])
    return {"variant": "omnimvs", "base_channels": C, "in_channels": cin}


def convert_omnimvs(state_dict) -> dict:
    """OmniMVS's weights (hyu-cvlab/omnimvs-pytorch ``OmniMVSNet.state_dict()``, its snapshot
    ``{"CH", "net_state_dict"}`` or a ``nn.DataParallel`` one) as fastsweep's
    ``variant="omnimvs"`` state dict: every official tensor, renamed, same shape and values.

    Raises ``ValueError`` naming the first tensor that is missing, unknown or of another shape.

    The result holds every parameter and BatchNorm buffer of the network; the sweep's geometry
    buffers come from the rig, so load it with ``strict=False`` and expect those alone missing::

        sd = torch.load("omnimvs_plus_ft.pt", map_location="cpu")
        net = OmniMVSNet(rig, num_indices=192, **omnimvs_config(sd))   # 4 cameras, as OmniMVS
        missing, unexpected = net.load_state_dict(convert_omnimvs(sd), strict=False)
        # missing == ["sweep.cameras", "sweep.inverse_depths"], unexpected == []

    With ``variant="omnimvs"``'s defaults — OmniMVS's feature-pixel convention
    (``feature_pixels="omnimvs"``, not SPEC §1's pixel centres), per-camera 2D BatchNorm in
    training, its 8-bit grey — the network computes what OmniMVS's does on its own geometry, to
    float64 rounding in eval and train mode (docs/network.md says how that was checked); with
    ``feature_pixels="centre"`` the same weights sample up to half a feature pixel elsewhere.
    """
    sd = _omnimvs_state(state_dict)
    cfg = omnimvs_config(sd)
    C, cin = cfg["base_channels"], cfg["in_channels"]
    fusion = sd.get("cost_computes.fusion.conv.weight")
    if fusion is None or fusion.ndim != 5 or fusion.shape[1] % C:
        raise ValueError(f"state_dict: cost_computes.fusion.conv.weight: expected (2C, K·C, 3, 3, 3) with C={C}, got "
                         f"{None if fusion is None else tuple(fusion.shape)}")
    names = _omnimvs_names(C, cin, fusion.shape[1] // C)
    for k in sd:
        if k not in names:
            raise ValueError(f"state_dict: {k}: not a tensor of OmniMVS's network (C={C})")
    out = {}
    for k, (dst, shape) in names.items():
        if k not in sd:
            raise ValueError(f"state_dict: {k} is missing (OmniMVS's network at C={C} has {len(names)} tensors)")
        if tuple(sd[k].shape) != tuple(shape):
            raise ValueError(f"state_dict: {k}: expected shape {tuple(shape)} at C={C}, got {tuple(sd[k].shape)}")
        out[dst] = sd[k]
    return out


def main(argv=None) -> int:
    """``python -m fastsweep.models list | info [NAME] | package CKPT --name ...``."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m fastsweep.models", description="The shipped models.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list", help="names of the shipped models")
    p = sub.add_parser("info", help="a model's metadata (JSON)")
    p.add_argument("name", nargs="?", default=DEFAULT)
    p = sub.add_parser("package", help="install a trained checkpoint here with its metadata")
    p.add_argument("checkpoint")
    p.add_argument("--name", required=True)
    p.add_argument("--description", required=True)
    p.add_argument("--command", required=True, help="the fastsweep train command that made it")
    p.add_argument("--eval", default=None, metavar="EVAL.json", help="fastsweep eval --out results to record")
    p.add_argument("--measured-on", default=None)
    p.add_argument("--rig", default=None, help="a line saying what the rig is")
    p.add_argument("--folder", default=FOLDER)
    args = ap.parse_args(argv)
    try:
        return _run(args)
    except (FileNotFoundError, ValueError) as e:
        # bad input (a missing file, a report or checkpoint it cannot read): one line, no traceback
        print(f"{ap.prog}: {e}", file=sys.stderr)
        return 2


def _run(args) -> int:
    if args.cmd == "list":
        for n in list_models():
            info = model_info(n)
            print(f"{n:<28s} {'installed' if info.installed else 'weights missing':<16s} {info.description}")
    elif args.cmd == "info":
        print(json.dumps(model_info(args.name).meta, indent=1))
    else:
        if args.eval is not None:  # the flag named, before the checkpoint is read or anything written
            try:
                eval_measures(read_eval_report(args.eval), args.eval)
            except (FileNotFoundError, ValueError) as e:
                raise ValueError(f"--eval: {e}") from None
        info = package(args.checkpoint, args.name, description=args.description, command=args.command,
                       eval_results=args.eval, measured_on=args.measured_on, rig=args.rig, folder=args.folder)
        print(f"installed {info.path} ({info.meta['bytes']} bytes, sha256 {info.sha256[:12]}...)")
    return 0
