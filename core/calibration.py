"""Calibrating the U-Net's uncertainty, so that one ``ulim`` means the same everywhere.

A network trained with Equation 7 learns ``σ`` from its training world; on
other ground it may be over- or under-confident by a roughly constant factor.
The factor that makes 95 % of cells fall within ``1.96 u`` of the truth is
fitted once on held-out scenes of the training world (never on the
independent validation world, which only measures the result) and stored in
the checkpoint's training record under ``calibration``, per epistemic mode
(:data:`core.config.EPISTEMIC`). Inference multiplies every cell's ``u`` by it.
"""

from __future__ import annotations

import numpy as np

from core.config import is_number
from core.errors import EmptyDataError, ParameterError

#: Share of cells whose error a calibrated ``1.96 u`` should cover.
TARGET_COVERAGE = 0.95
#: The normal quantile of :data:`TARGET_COVERAGE`.
Z95 = 1.959963984540054


def coverage(error: np.ndarray, u: np.ndarray, z: float = Z95) -> float:
    """Share of cells with ``|error| <= z · u`` (finite pairs only)."""
    error, u = np.asarray(error, dtype=np.float64), np.asarray(u, dtype=np.float64)
    ok = np.isfinite(error) & np.isfinite(u)
    if not ok.any():
        raise EmptyDataError("no cell has both an error and an uncertainty")
    return float(np.mean(np.abs(error[ok]) <= z * u[ok]))


def fit_scale(error: np.ndarray, u: np.ndarray, target: float = TARGET_COVERAGE) -> float:
    """The factor ``s`` for which ``|error| <= 1.96 · s · u`` holds for ``target`` of the cells.

    It is the ``target`` quantile of ``|error| / (1.96 u)``.
    """
    if not 0 < target < 1:
        raise ParameterError(f"target coverage must be in (0, 1), got {target!r}")
    error, u = np.asarray(error, dtype=np.float64), np.asarray(u, dtype=np.float64)
    ok = np.isfinite(error) & np.isfinite(u) & (u > 0)
    if not ok.any():
        raise EmptyDataError("no cell has both an error and a positive uncertainty")
    return float(np.quantile(np.abs(error[ok]) / (Z95 * u[ok]), target))


def scale_of(training: dict, epistemic: str) -> float:
    """The checkpoint's calibration factor for ``epistemic`` (1 when it records none)."""
    entry = (training or {}).get("calibration", {}).get(epistemic, {})
    scale = entry.get("u_scale", 1.0) if isinstance(entry, dict) else 1.0
    if not (is_number(scale) and np.isfinite(scale) and scale > 0):
        raise ParameterError(
            f"the checkpoint's calibration for {epistemic!r} has u_scale {scale!r}; "
            "expected a positive number")
    return float(scale)


def cell_errors(model, crops: np.ndarray, targets: np.ndarray, ks: tuple[int, ...],
                max_correction: float, batch: int = 16, progress=None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Correction errors and uncalibrated ``u`` of every output cell of ``crops``.

    ``crops`` are network inputs ``(n, 1, patch, patch)``, ``targets`` the
    true corrections ``(n, out, out)``; cells whose target exceeds
    ``max_correction`` (left out of training, 2.1.2) are left out here too.
    The network runs in the dihedral frames ``ks`` and its passes are mixed
    as inference does (:func:`core.inference.frames` gives a mode's frames).
    """
    import torch

    from core.displacement import combined_uncertainty
    from core.inference import mixture, run_frames
    from core.progress import Progress

    progress = progress or Progress()
    errors, us = [], []
    with torch.inference_mode():
        for s in range(0, len(crops), batch):
            y = run_frames(model, torch.from_numpy(crops[s:s + batch]), ks)
            c, lv, ep = mixture(y[:, :, 0], y[:, :, 1])
            t = targets[s:s + batch]
            keep = np.abs(t) <= max_correction
            errors.append((c - t)[keep])
            us.append(combined_uncertainty(lv, ep)[keep])
            progress.step(min(s + batch, len(crops)) / len(crops),
                          f"calibration: {min(s + batch, len(crops))} of {len(crops)} patches")
    return np.concatenate(errors), np.concatenate(us)


def calibrate(model, crops: np.ndarray, targets: np.ndarray, max_correction: float,
              modes=None, progress=None) -> dict:
    """The calibration record of a network: per epistemic mode, its factor and coverages.

    Returns ``{mode: {"u_scale", "coverage_before", "coverage_after", "cells"}}``
    for every mode of :data:`core.config.EPISTEMIC` (or ``modes``).
    """
    from core.config import EPISTEMIC
    from core.inference import frames
    from core.progress import Progress

    progress = progress or Progress()
    modes = tuple(modes or EPISTEMIC)
    out = {}
    for i, mode in enumerate(modes):
        err, u = cell_errors(model, crops, targets, frames(mode), max_correction,
                             progress=progress.sub(i / len(modes), (i + 1) / len(modes)))
        scale = fit_scale(err, u)
        out[mode] = {"u_scale": scale, "coverage_before": coverage(err, u),
                     "coverage_after": coverage(err, scale * u), "cells": int(err.size)}
    return out
