"""fastsweep: fast, exact spherical-sweep ops for wide-baseline omnidirectional stereo.

The three hot spots of an OmniMVS-style pipeline, as drop-in PyTorch ops with their own
backward: :func:`sweep` (fisheye features -> ``(B, K·C, D, H, W)``), :func:`softargmax_confidence`
(soft-argmax, expectation, confidence, entropy over depth) and :func:`resample` (trilinear
swept-volume resampling at the predicted index). ``fastsweep.reference`` holds their pure-PyTorch
twins. See SPEC §5 for the API contract.
"""

import importlib.abc as _abc
import importlib.util as _ilu
import os as _os
import sys as _sys


class _SourceCheckout(_abc.MetaPathFinder):
    """kernels/ and reference/ install as fastsweep.kernels / fastsweep.reference (setuptools
    package-dir). Run from a source checkout without an install (the GPU machine, scripts in
    bench/), they sit beside this package: this finder, last on ``sys.meta_path``, maps them the
    same way when no installed copy answers first (nothing is imported until asked for)."""

    root = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))

    def find_spec(self, name, path=None, target=None):
        head, _, tail = name.partition(".")
        if head != __name__ or tail not in ("kernels", "reference"):
            return None
        init = _os.path.join(self.root, tail, "__init__.py")
        if not _os.path.exists(init):
            return None
        return _ilu.spec_from_file_location(name, init, submodule_search_locations=[_os.path.dirname(init)])


if not any(isinstance(f, _SourceCheckout) for f in _sys.meta_path):
    _sys.meta_path.append(_SourceCheckout())

# The public names load on first use (PEP 562): ``import fastsweep`` costs no torch import, so the
# command line answers ``--help`` at once. Any use of an op (``fs.sweep``, ``import fastsweep.ops``)
# registers the ``torch.ops.fastsweep`` ops.
_LAZY = {
    "CameraModel": "cameras", "KannalaBrandtModel": "cameras", "OCamModel": "cameras", "Rig": "cameras",
    "load_omnimvs_images": "cameras", "rodrigues": "cameras",
    "depth_to_index": "geometry", "equirect_rays": "geometry", "index_to_depth": "geometry",
    "index_to_inverse_depth": "geometry", "index_to_points": "geometry", "inverse_depth_to_index": "geometry",
    "inverse_depths": "geometry", "normals_from_index": "geometry", "normals_from_index_plane_fit": "geometry",
    "sweep_grid": "geometry",
    "resample": "ops", "softargmax_confidence": "ops", "sweep": "ops", "sweep_conv": "ops",
    "SoftArgmaxOutput": "types",
}
_SUBMODULES = ("losses", "metrics", "reference", "kernels", "ops", "nn", "cameras", "geometry", "types",
               "synthetic", "data", "evaluate", "inference", "classical", "pictures", "export", "checkpoint",
               "models", "train", "testing", "commands", "cli", "checks", "dtypes", "backend", "protocol",
               "packed_rig")

__version__ = "0.1.0"

__all__ = [
    "CameraModel", "OCamModel", "KannalaBrandtModel", "Rig", "rodrigues", "load_omnimvs_images",
    "equirect_rays", "inverse_depths", "index_to_inverse_depth", "inverse_depth_to_index",
    "index_to_depth", "depth_to_index", "sweep_grid", "index_to_points", "normals_from_index",
    "normals_from_index_plane_fit",
    "sweep", "softargmax_confidence", "resample", "sweep_conv", "SoftArgmaxOutput",
    "reference", "losses", "metrics",
]


def __getattr__(name: str):
    import importlib

    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module 'fastsweep' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY) | set(_SUBMODULES))
