"""The ground filters the paper compares the U-Net with (2.2): SMRF, CSF and ATIN.

Each is a :class:`GroundFilter`, a function that marks a cloud's ground
points under its parameter dataclass; :data:`FILTERS` maps the method names
to them. The pipeline imports this module only when a filter runs, so that
starting the GUI does not pay for three filters' imports.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from core.atin import ATINParams, atin_ground
from core.csf import CSFParams, csf_ground
from core.progress import Progress
from core.smrf import SMRFParams, smrf_ground


class GroundFilter(Protocol):
    """Marks the ground points of one epoch's cloud."""

    def __call__(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, params=None,
                 progress: Progress | None = None) -> np.ndarray:
        """Boolean mask, ``True`` for ground, one entry per point."""


@dataclass(frozen=True)
class FilterMethod:
    """A ground filter and the dataclass of its parameters (defaults: the paper's)."""

    params: type
    ground: GroundFilter


FILTERS: dict[str, FilterMethod] = {
    "smrf": FilterMethod(SMRFParams, smrf_ground),
    "csf": FilterMethod(CSFParams, csf_ground),
    "atin": FilterMethod(ATINParams, atin_ground),
}
