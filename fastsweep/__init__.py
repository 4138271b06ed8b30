"""fastsweep: fast, exact spherical-sweep ops for wide-baseline omnidirectional stereo.

The three hot spots of an OmniMVS-style pipeline, as drop-in PyTorch ops with their own
backward: :func:`sweep` (fisheye features -> ``(B, K·C, D, H, W)``), :func:`softargmax_confidence`
(soft-argmax, expectation, confidence, entropy over depth) and :func:`resample` (trilinear
swept-volume resampling at the predicted index). ``fastsweep.reference`` holds their pure-PyTorch
twins. See SPEC §5 for the API contract.
"""

import importlib.util as _ilu
import os as _os
import sys as _sys


def _map_source_checkout() -> None:
    # kernels/ and reference/ install as fastsweep.kernels / fastsweep.reference (setuptools
    # package-dir). Run from a source checkout without an install (the GPU machine, scripts in
    # bench/), they sit beside this package: map them the same way.
    root = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
    for name in ("reference", "kernels"):
        full = f"{__name__}.{name}"
        if full in _sys.modules or _ilu.find_spec(full) is not None:
            continue
        init = _os.path.join(root, name, "__init__.py")
        if _os.path.exists(init):
            spec = _ilu.spec_from_file_location(full, init, submodule_search_locations=[_os.path.dirname(init)])
            module = _ilu.module_from_spec(spec)
            _sys.modules[full] = module
            spec.loader.exec_module(module)


_map_source_checkout()

from . import losses, metrics, reference  # noqa: E402
from .cameras import CameraModel, KannalaBrandtModel, OCamModel, Rig, load_omnimvs_images, rodrigues
from .geometry import (
    depth_to_index,
    equirect_rays,
    index_to_depth,
    index_to_inverse_depth,
    index_to_points,
    inverse_depth_to_index,
    inverse_depths,
    normals_from_index,
    normals_from_index_plane_fit,
    sweep_grid,
)
from .ops import resample, softargmax_confidence, sweep, sweep_conv
from .types import SoftArgmaxOutput

__version__ = "0.1.0"

__all__ = [
    "CameraModel", "OCamModel", "KannalaBrandtModel", "Rig", "rodrigues", "load_omnimvs_images",
    "equirect_rays", "inverse_depths", "index_to_inverse_depth", "inverse_depth_to_index",
    "index_to_depth", "depth_to_index", "sweep_grid", "index_to_points", "normals_from_index",
    "normals_from_index_plane_fit",
    "sweep", "softargmax_confidence", "resample", "sweep_conv", "SoftArgmaxOutput",
    "reference", "losses", "metrics",
]
