"""Terrain, noise fields and mining subsidence of the validation world.

Everything here is a deterministic function of coordinates once drawn, so the
bare earth that the points are generated over can be evaluated again, exactly,
wherever the truth is scored.
"""

import math

import numpy as np
from scipy import ndimage, special


class Raster:
    """Values on a regular node grid, sampled at arbitrary coordinates.

    Parameters
    ----------
    values : numpy.ndarray
        2-D array, row ``i`` at ``y0 + i * step``, column ``j`` at ``x0 + j * step``.
    x0, y0 : float
        Coordinates of node ``[0, 0]``.
    step : float
        Node spacing in metres.
    """

    def __init__(self, values: np.ndarray, x0: float, y0: float, step: float):
        self.values = np.ascontiguousarray(values)
        self.x0, self.y0, self.step = float(x0), float(y0), float(step)

    @classmethod
    def empty(cls, bounds, step: float, dtype=np.float32, fill=0) -> "Raster":
        """A raster covering ``bounds`` (xmin, ymin, xmax, ymax) filled with ``fill``."""
        nx, ny = _shape(bounds, step)
        return cls(np.full((ny, nx), fill, dtype=dtype), bounds[0], bounds[1], step)

    def nodes(self) -> tuple[np.ndarray, np.ndarray]:
        """Coordinates of every node, as two arrays shaped like ``values``."""
        ny, nx = self.values.shape
        return np.meshgrid(self.x0 + self.step * np.arange(nx), self.y0 + self.step * np.arange(ny))

    def __call__(self, x, y) -> np.ndarray:
        """Bilinear interpolation; coordinates outside the grid take the edge value."""
        ny, nx = self.values.shape
        fx = (np.asarray(x, dtype=np.float64) - self.x0) / self.step
        fy = (np.asarray(y, dtype=np.float64) - self.y0) / self.step
        j = np.clip(np.floor(fx).astype(np.intp), 0, nx - 2)
        i = np.clip(np.floor(fy).astype(np.intp), 0, ny - 2)
        tx = np.clip(fx - j, 0.0, 1.0)
        ty = np.clip(fy - i, 0.0, 1.0)
        flat = self.values.ravel()
        k = i * nx + j
        v00, v01 = flat[k], flat[k + 1]
        v10, v11 = flat[k + nx], flat[k + nx + 1]
        low = v00 + (v01 - v00) * tx
        high = v10 + (v11 - v10) * tx
        return low + (high - low) * ty

    def nearest(self, x, y) -> np.ndarray:
        """Value of the nearest node (for masks and labels, which must not be blended)."""
        ny, nx = self.values.shape
        j = np.clip(np.rint((np.asarray(x) - self.x0) / self.step).astype(np.intp), 0, nx - 1)
        i = np.clip(np.rint((np.asarray(y) - self.y0) / self.step).astype(np.intp), 0, ny - 1)
        return self.values[i, j]


def _shape(bounds, step: float) -> tuple[int, int]:
    """Node counts (nx, ny) of a grid that covers ``bounds`` with one node to spare."""
    nx = int(math.ceil((bounds[2] - bounds[0]) / step)) + 2
    ny = int(math.ceil((bounds[3] - bounds[1]) / step)) + 2
    return nx, ny


def smooth_noise(rng: np.random.Generator, bounds, step: float, corr: float) -> Raster:
    """Unit-variance Gaussian random field with correlation length ``corr`` metres.

    White noise blurred by a Gaussian: cheap, isotropic and free of grid artefacts
    at the scales used (tussocks, clods, patches of lodging or poor texture).
    """
    nx, ny = _shape(bounds, step)
    white = rng.standard_normal((ny, nx), dtype=np.float32)
    field = ndimage.gaussian_filter(white, corr / step, mode="reflect")
    field /= max(float(field.std()), 1e-12)
    return Raster(field, bounds[0], bounds[1], step)


def fractal_relief(rng: np.random.Generator, bounds, relief: float, beta: float,
                   slope: float, aspect: float, max_slope: float = 0.10,
                   step: float = 1.0) -> Raster:
    """Gently undulating farmland relief: power-law noise plus a regional slope.

    Parameters
    ----------
    relief : float
        Peak-to-peak height of the undulation over the scene, metres.
    beta : float
        Spectral exponent of the undulation (about 3: smooth hills, little roughness).
    slope, aspect : float
        Regional gradient (m/m) and the direction it falls towards (radians from east).
    max_slope : float
        The undulation is scaled down where needed so no node is steeper than this.
    """
    nx, ny = _shape(bounds, step)
    # Synthesise on a grid twice the scene so the FFT's periodicity stays out of view.
    n = 1 << int(math.ceil(math.log2(2 * max(nx, ny))))
    k = np.hypot(*np.meshgrid(np.fft.fftfreq(n, step), np.fft.fftfreq(n, step)))
    amplitude = (k * k + (1.0 / 400.0) ** 2) ** (-beta / 4.0)
    amplitude[0, 0] = 0.0
    spectrum = amplitude * (rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n)))
    wave = np.real(np.fft.ifft2(spectrum))[:ny, :nx]
    wave = (wave - wave.min()) / max(float(np.ptp(wave)), 1e-12) * relief
    gy, gx = np.gradient(wave, step)
    steepest = float(np.hypot(gx, gy).max())
    room = max_slope - slope
    if steepest > room:
        wave *= max(room, 0.0) / steepest
    xs, ys = np.meshgrid(bounds[0] + step * np.arange(nx), bounds[1] + step * np.arange(ny))
    xc, yc = (bounds[0] + bounds[2]) / 2, (bounds[1] + bounds[3]) / 2
    plane = -slope * ((xs - xc) * math.cos(aspect) + (ys - yc) * math.sin(aspect))
    return Raster(wave + plane, bounds[0], bounds[1], step)


def subsidence(x, y, spec: dict | None) -> np.ndarray:
    """Vertical displacement (negative down) of a mining subsidence trough.

    ``spec["kind"]`` is ``"point"`` for the Knothe influence function of a small
    extraction, ``exp(-pi r^2 / R^2)``, or ``"panel"`` for a rectangular longwall
    panel, the Knothe integral over the panel: a product of error-function ramps
    along and across it, normalised so the deepest point is ``depth``.
    """
    x = np.asarray(x, dtype=np.float64)
    if spec is None:
        return np.zeros_like(x)
    dx, dy = x - spec["x"], np.asarray(y, dtype=np.float64) - spec["y"]
    radius, depth = spec["radius"], spec["depth"]
    if spec["kind"] == "point":
        return -depth * np.exp(-math.pi * (dx * dx + dy * dy) / radius ** 2)
    ca, sa = math.cos(spec["angle"]), math.sin(spec["angle"])
    along, across = dx * ca + dy * sa, -dx * sa + dy * ca

    def ramp(t, half):
        scale = math.sqrt(math.pi) / radius
        return 0.5 * (special.erf(scale * (t + half)) - special.erf(scale * (t - half)))

    peak = ramp(0.0, spec["length"] / 2) * ramp(0.0, spec["width"] / 2)
    return -depth * ramp(along, spec["length"] / 2) * ramp(across, spec["width"] / 2) / peak


def hash01(*keys) -> np.ndarray:
    """Uniform [0, 1) numbers from integer keys (splitmix64), identical on every call.

    Used for per-plant and per-tree properties so that the same plant has the same
    height wherever and whenever it is looked at, without storing millions of plants.
    """
    h = np.uint64(0x9E3779B97F4A7C15)
    with np.errstate(over="ignore"):
        for key in keys:
            h = h ^ (np.asarray(key).astype(np.int64).astype(np.uint64) + np.uint64(0x632BE59BD9B4E019))
            h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            h = h ^ (h >> np.uint64(31))
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)
