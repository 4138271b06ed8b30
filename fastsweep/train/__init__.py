"""Training :class:`fastsweep.nn.OmniMVSNet` with the paper's recipe (``fastsweep train`` is the
command over it; from Python: ``fastsweep.train.train(TrainConfig(...))``).

The recipe (paper §IV-A, SPEC §3–4): SGD, lr 0.003, batch 4, λ_v = 0.5, λ_c = 1, λ_n = 1; the
loss is one of the paper's three guidances:

* ``conf``: ``L_conf = (1 + λ_c ĉ)·smoothL1(d̂, d*) − λ_c log ĉ``;
* ``ent``: the OmniMVS baseline ``L_ent = smoothL1(d̂, d*) + λ_h·max(ĥ − log k, 0)``, λ_h = 1, k = 10;
* ``conf+normal``: ``L_conf + λ_n·L_normal`` with the normal head (the paper's full model).

The paper gives no momentum; SGD here uses momentum 0.9 (``momentum``; 0 is plain SGD).

Data: fresh synthetic scenes rendered on the training device every step (the default rig, or a
``rig`` config.yaml so the network learns *that* rig's geometry; ``image_scale`` shrinks the
images), or ``data``, an OmniMVS-format dataset with ground truth. Validation on held-out
scenes (seeds disjoint from every training seed, the same for every run), or on the dataset's
test split, measured by :func:`fastsweep.evaluate.evaluate` as ``fastsweep eval`` measures.

Output folder (``out``): ``checkpoint.pt`` (weights, optimiser, step, config, rig, RNG state and
the partial log window: what ``resume`` continues from exactly), ``model.pt`` at the end (no
optimiser state: the file to ship or pass to ``eval`` / ``predict``), ``metrics.jsonl`` (one
JSON object per logged step and per validation), ``loss.png`` and ``val.png``, ``config.json``,
``summary.json`` (what :func:`train` returns, less the history). A fresh run refuses a folder that
holds a run; ``resume`` continues a run in its own folder or in one that holds no run (its history
copied there) and keeps the run's fields; ``init`` starts a new run from weights (a fastsweep
checkpoint, a shipped model, OmniMVS's released weights: :func:`fastsweep.inference.read_weights`)
for the run's rig, with the weights' network. No checkpoint is written before its steps' loss and
its weights are found finite.

Multi-GPU: under ``torchrun --nproc-per-node N -m fastsweep train ...``, ``batch_size`` is the
global batch (the paper's 4), split over the ranks; each rank renders its own share of the step's
scenes (seeds offset by rank, so N ranks see exactly the scenes of one process with the whole
batch); BatchNorm is synchronised on CUDA and the loss is normalised by the global valid-pixel
count, so the step is that of one process on the combined batch. Rank 0 writes.

The pieces, one module each: :mod:`.config` (TrainConfig), :mod:`.distributed`, :mod:`.step`
(loss and optimiser step), :mod:`.sources` (rig, network, training and validation batches),
:mod:`.validation`, :mod:`.log` (metrics.jsonl, the log window, the progress bar), :mod:`.loop`
(the loop, checkpoint and resume).
"""

from .config import LOSSES, TrainConfig
from .distributed import Dist
from .loop import RUN_FILES, train
from .sources import SyntheticSource, build_network, training_rig
from .step import compute_loss, train_step
from .validation import validate

__all__ = ["TrainConfig", "train", "build_network", "compute_loss", "train_step", "validate", "training_rig",
           "Dist", "SyntheticSource", "LOSSES", "RUN_FILES"]
