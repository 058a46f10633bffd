"""All parameters of the method, with the paper's values as defaults.

The paper is Gruszczyński et al., "Determining Vertical Displacement of
Agricultural Areas Using UAV-Photogrammetry and a Heteroscedastic Deep
Learning Model" (``shared/method/paper.md``); section numbers below refer to it.
Lengths are metres unless a name says ``cells``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

from core.errors import ParameterError

#: Methods that :func:`core.pipeline.run` knows.
def is_number(value) -> bool:
    """A real number as a parameter value: an int or a float, never a bool.

    Python counts ``True`` as the integer 1; a flag where a number belongs is
    a mistake to report, not a value of 1.
    """
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def is_count(value) -> bool:
    """A whole number as a parameter value: an int, never a bool."""
    return isinstance(value, int) and not isinstance(value, bool)


#: The ground filters of the paper's comparison (:mod:`core.ground_filters`).
FILTER_METHODS = ("smrf", "csf", "atin")
METHODS = ("unet", "none", *FILTER_METHODS)
#: Arithmetic choices of network inference.
PRECISIONS = ("fp32", "bf16", "fp16")
#: Estimates of the network's epistemic uncertainty: none, or the spread of its
#: corrections over the 8 exact grid rotations and reflections of each patch.
EPISTEMIC = ("none", "tta4", "tta")


@dataclass(frozen=True)
class PipelineConfig:
    """Typed, validated parameters of one displacement run.

    Attributes
    ----------
    cell_size : float
        Side of a ``uni`` cell (2.1.1: 5 cm).
    sparse_cell : float
        Side of an ``hsparse`` cell in outlier removal (Figure 3: 1 m).
    opening_radius : float
        Radius of the morphological opening in outlier removal (Figure 3: 2 m).
    slope_thresh : float
        Outlier threshold ``slopethresh`` (Figure 3: 10 m).
    gauss_size_cells : int
        Side of the Gaussian kernel giving ``hgauss`` (2.1.1: 41 cells).
    gauss_sigma_cells : float
        Standard deviation of that kernel (2.1.1: 10 cells).
    patch_cells : int
        Side of the network input patch centred on a node (2.1.3: 204).
    output_cells : int
        Side of the network output, the node's square (2.1.3: 20).
    ulim : float
        Uncertainty limit: cells with ``u >= ulim`` are discarded (2.1.4;
        the paper tests 0.15, 0.20 and 0.25 m).
    max_correction : float
        Cells whose ``|correction|`` exceeds this are discarded (2.1.4: 5 m).
    max_empty_fraction : float
        A node is not determined when this fraction or more of its square's
        ``uni`` cells is empty in either epoch (2.1.4: 50 %).
    node_spacing : float
        Spacing of the regular node grid (2.1.4: 10 m).
    node_origin : tuple of float
        A point of the node lattice; nodes sit at ``origin + k * spacing``.
    method : str
        ``"unet"`` (the paper's algorithm), ``"none"`` (its "w/o filtering"
        baseline) or a ground filter it compares with: ``"smrf"``, ``"csf"``,
        ``"atin"`` (2.2).
    batch_size : int
        Patches per network forward pass; bounds inference memory.
    chunk_points : int
        Points read per chunk when streaming LAS/LAZ.
    device : str
        ``"auto"`` (cuda, then mps, then cpu) or a torch device string.
    precision : str
        Arithmetic of network inference: ``"fp32"``, ``"bf16"`` (autocast;
        2-4x faster on CPUs with AMX and on recent GPUs) or ``"fp16"``
        (autocast, for GPUs).
    epistemic : str
        ``"tta"``: every patch also goes through the network in the 8 grid
        rotations and reflections; the correction is their mean, and the
        variance of the 8 corrections adds to the predicted one, so that
        ``u² = mean σ² + var(correction)``. ``"tta4"``: the same with the 4
        rotations only (half the inference). ``"none"``: one pass, ``u = σ``
        (the paper's Equation 8).
    """

    cell_size: float = 0.05
    sparse_cell: float = 1.0
    opening_radius: float = 2.0
    slope_thresh: float = 10.0
    gauss_size_cells: int = 41
    gauss_sigma_cells: float = 10.0
    patch_cells: int = 204
    output_cells: int = 20
    ulim: float = 0.20
    max_correction: float = 5.0
    max_empty_fraction: float = 0.5
    node_spacing: float = 10.0
    node_origin: tuple[float, float] = field(default=(0.0, 0.0))
    method: str = "unet"
    batch_size: int = 32
    chunk_points: int = 1_000_000
    device: str = "auto"
    precision: str = "fp32"
    epistemic: str = "tta"

    def __post_init__(self) -> None:
        positive = ("cell_size", "sparse_cell", "opening_radius", "slope_thresh",
                    "gauss_sigma_cells", "ulim", "max_correction", "node_spacing")
        for name in positive:
            value = getattr(self, name)
            if not (is_number(value) and math.isfinite(value) and value > 0):
                raise ParameterError(f"{name} must be a positive number, got {value!r}")
        for name in ("gauss_size_cells", "patch_cells", "output_cells", "batch_size",
                     "chunk_points"):
            value = getattr(self, name)
            if not (is_count(value) and value > 0):
                raise ParameterError(f"{name} must be a positive integer, got {value!r}")
        if self.gauss_size_cells % 2 != 1:
            raise ParameterError(
                f"gauss_size_cells must be odd so the kernel has a centre, got {self.gauss_size_cells}")
        if (self.patch_cells - self.output_cells) % 2:
            raise ParameterError(
                f"patch_cells - output_cells must be even to centre the output, got "
                f"{self.patch_cells} - {self.output_cells}")
        if not 0 < self.max_empty_fraction <= 1:
            raise ParameterError(
                f"max_empty_fraction must be in (0, 1], got {self.max_empty_fraction!r}")
        if self.precision not in PRECISIONS:
            raise ParameterError(
                f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.epistemic not in EPISTEMIC:
            raise ParameterError(
                f"epistemic must be one of {', '.join(EPISTEMIC)}, got {self.epistemic!r}")
        if self.method not in METHODS:
            raise ParameterError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        ratio = self.sparse_cell / self.cell_size
        if abs(ratio - round(ratio)) > 1e-9:
            raise ParameterError(
                f"sparse_cell ({self.sparse_cell}) must be a whole multiple of cell_size "
                f"({self.cell_size})")
        for name in ("node_spacing",):
            ratio = getattr(self, name) / self.cell_size
            if abs(ratio - round(ratio)) > 1e-9:
                raise ParameterError(
                    f"{name} ({getattr(self, name)}) must be a whole multiple of cell_size "
                    f"({self.cell_size}) so nodes fall on cell corners")
        if len(self.node_origin) != 2 or not all(math.isfinite(v) for v in self.node_origin):
            raise ParameterError(f"node_origin must be two finite numbers, got {self.node_origin!r}")
        for v in self.node_origin:
            ratio = v / self.cell_size
            if abs(ratio - round(ratio)) > 1e-6:
                raise ParameterError(
                    f"node_origin {self.node_origin!r} must lie on the {self.cell_size} m cell "
                    "lattice so nodes fall on cell corners")

    @property
    def square_size(self) -> float:
        """Side of a node's square, the area of the network output (1 m)."""
        return self.output_cells * self.cell_size

    @property
    def sparse_factor(self) -> int:
        """``uni`` cells per ``hsparse`` cell along one axis (20)."""
        return round(self.sparse_cell / self.cell_size)

    @property
    def margin(self) -> float:
        """Context needed around the node squares, rounded up to whole sparse cells.

        Half a patch for the network, the Gaussian's radius, and the opening
        radius plus one sparse cell for outlier removal.
        """
        need = (self.patch_cells / 2 * self.cell_size
                + (self.gauss_size_cells // 2) * self.cell_size
                + self.opening_radius + self.sparse_cell)
        return math.ceil(need / self.sparse_cell) * self.sparse_cell

    def replace(self, **changes) -> PipelineConfig:
        """Return a copy with ``changes`` applied (and validated)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise ParameterError(f"unknown parameter(s): {', '.join(sorted(unknown))}")
        return PipelineConfig(**{**asdict(self), **changes})

    def to_dict(self) -> dict:
        """Plain-JSON form for the run record."""
        d = asdict(self)
        d["node_origin"] = list(self.node_origin)
        return d
