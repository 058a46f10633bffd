"""Per-node network inference (paper, 2.1.4).

For each node the ``patch_cells`` × ``patch_cells`` window of ``hdgauss``
centred on it goes through the U-Net, which returns the correction and
``ln σ²`` of the ``output_cells`` × ``output_cells`` cells of the node's square.
Patches are cut and run in bounded batches, so memory does not grow with the
number of nodes.

With ``config.epistemic == "tta"`` each patch also runs in the 8 exact grid
rotations and reflections (the network was trained on all of them); with
``"tta4"`` in the 4 rotations. Where
the network knows the ground the 8 answers agree; where it is guessing they
scatter, and their variance is the epistemic part of the uncertainty. The
mixture of the 8 Gaussians gives the returned values: the mean correction
and ``ln`` of the mean ``σ²``; the variance of the corrections comes apart.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import core
from core.config import PipelineConfig
from core.errors import ModelError, ParameterError
from core.nodes import NodeSquares
from core.progress import Progress


#: Where the shipped default network lives (``resources/`` beside the packages).
DEFAULT_MODEL = Path(core.__file__).resolve().parent.parent / "resources" / "model" / "default.pt"


def load_model(path: Path | None, config: PipelineConfig):
    """Load a U-Net checkpoint (the shipped default when ``path`` is None) for ``config``."""
    from core import network

    path = DEFAULT_MODEL if path is None else Path(path)
    if not path.exists():
        if path == DEFAULT_MODEL:
            raise ModelError(
                f"no default model at {path}; pass --model PATH or use --method none")
        raise ModelError(f"{path}: model checkpoint does not exist")
    device = network.select_device(config.device)
    loaded = network.load_checkpoint(path, device=device,
                                     expect=network.expected_convention(config))
    # channels_last lets oneDNN pick its fastest convolution kernels.
    loaded.model.to(memory_format=network.torch.channels_last)
    return loaded, device



def autocast(device, precision: str):
    """The autocast context of a precision: none for fp32, bf16 or fp16 otherwise.

    bf16 pays on CPUs with AMX and on recent GPUs; fp16 is meant for GPUs
    (CPU autocast supports it, but without a speed-up on most CPUs).
    """
    import torch

    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)
    return torch.autocast(torch.device(device).type, dtype=dtype or torch.bfloat16,
                          enabled=dtype is not None)


def padded_batch(size: int, batch_size: int) -> int:
    """The batch a forward pass of ``size`` patches runs at: the next power of two, capped."""
    return min(1 << max(size - 1, 0).bit_length(), max(batch_size, size))


#: The dihedral frames (0: as is; 1-3 rotations; 4-7 their reflections) of each mode.
FRAMES = {"none": (0,), "tta4": (0, 1, 2, 3), "tta": tuple(range(8))}


def frames(epistemic: str) -> tuple[int, ...]:
    """The dihedral frames each patch goes through for ``epistemic``."""
    return FRAMES[epistemic]


def _dihedral(t, k: int, inverse: bool = False):
    """Frame ``k`` of the 8 grid rotations/reflections of a tensor's last two axes."""
    import torch

    if inverse:
        t = torch.rot90(t, -(k % 4), dims=(-2, -1))
        return torch.flip(t, dims=(-1,)) if k >= 4 else t
    t = torch.flip(t, dims=(-1,)) if k >= 4 else t
    return torch.rot90(t, k % 4, dims=(-2, -1))


def mixture(corrections: np.ndarray, log_variances: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean correction, ``ln`` of the mean ``σ²`` and the corrections' variance over axis 0.

    Computed in float64 and shifted by the largest ``ln σ²``, so that equal
    passes give back their own values exactly.
    """
    c = corrections.astype(np.float64)
    lv = log_variances.astype(np.float64)
    top = lv.max(axis=0)
    mean_lv = top + np.log(np.mean(np.exp(lv - top), axis=0))
    return (c.mean(axis=0).astype(np.float32), mean_lv.astype(np.float32),
            c.var(axis=0).astype(np.float32))


def run_frames(model, x, ks: tuple[int, ...]) -> np.ndarray:
    """The network's output for ``x`` in each frame of ``ks``, mapped back: ``(len(ks), n, 2, h, w)``."""
    out = []
    for k in ks:
        y = model(_dihedral(x, k) if k else x).float()
        out.append((_dihedral(y, k, inverse=True) if k else y).cpu().numpy())
    return np.stack(out)


def predict_squares(hdgauss: np.ndarray, squares: NodeSquares, which: np.ndarray, model,
                    config: PipelineConfig, device=None, progress: Progress | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Corrections and log-variances of the cells of selected node squares.

    Parameters
    ----------
    hdgauss : ndarray of float32
        The network input raster, on ``squares.grid``.
    squares : NodeSquares
        Node squares on that raster.
    which : ndarray of bool
        Nodes to infer; the rows of the others are ``NaN``.
    model : torch.nn.Module
        The U-Net, in eval mode, on ``device``.
    config : PipelineConfig
        Patch and output sizes, batch size.
    device : torch.device, optional
        Where ``model`` lives (default: its parameters' device).
    progress : Progress, optional
        Reported and checked for cancellation after every batch.

    Returns
    -------
    correction, log_variance : ndarray of float32, shape (n_nodes, output_cells²)
    epistemic : ndarray of float32 or None
        Variance of the corrections over the test-time frames (m²), or
        ``None`` for ``config.epistemic == "none"``.
    """
    import torch

    progress = progress or Progress()
    if device is None:
        device = next(model.parameters()).device
    device = torch.device(device)
    n = len(squares.row)
    cells = config.output_cells ** 2
    correction = np.full((n, cells), np.nan, dtype=np.float32)
    log_variance = np.full((n, cells), np.nan, dtype=np.float32)
    ks = frames(config.epistemic)
    epistemic = np.full((n, cells), np.nan, dtype=np.float32) if len(ks) > 1 else None
    todo = np.flatnonzero(which)
    if not squares.fits[todo].all():
        raise ParameterError(
            f"{int((~squares.fits[todo]).sum())} of the requested node patches do not lie on "
            f"the {hdgauss.shape[0]} x {hdgauss.shape[1]} raster")
    with torch.inference_mode(), autocast(device, config.precision):
        for start in range(0, todo.size, config.batch_size):
            batch = todo[start:start + config.batch_size]
            rows, cols = squares.window_index(config.patch_cells, batch)
            side = config.patch_cells
            # Batches are padded to a power of two: with a handful of shapes the
            # kernels' buffers are reused instead of fragmenting memory tile after
            # tile, and a node's result does not depend on how many share its batch.
            patches = np.zeros((padded_batch(batch.size, config.batch_size), 1, side, side),
                               dtype=np.float32)
            patches[:batch.size, 0] = hdgauss[rows, cols]
            x = torch.from_numpy(patches).to(device, memory_format=torch.channels_last)
            y = run_frames(model, x, ks)[:, :batch.size]
            if epistemic is None:
                correction[batch] = y[0, :, 0].reshape(batch.size, cells)
                log_variance[batch] = y[0, :, 1].reshape(batch.size, cells)
            else:
                c, lv, ep = mixture(y[:, :, 0], y[:, :, 1])
                correction[batch] = c.reshape(batch.size, cells)
                log_variance[batch] = lv.reshape(batch.size, cells)
                epistemic[batch] = ep.reshape(batch.size, cells)
            progress.step((start + batch.size) / todo.size,
                          f"U-Net: {start + batch.size} of {todo.size} patches")
    return correction, log_variance, epistemic
