"""Training the U-Net (paper, sections 2.1.2 and 2.1.3).

Training images are ``hdgauss`` rasters with their target corrections
``uni − reference``; cells whose ``|correction|`` exceeds ``max_correction``
are left out of the loss, and cells without a reference make a crop
incomplete. Each epoch draws one random 204×204 crop per image (redrawn
while incomplete) with a random rotation; the validation set is cropped
once on a fixed 15 m grid. The loss is Equation 7; the optimiser RMSprop with
the paper's settings; validation runs every 50 iterations and training stops
after 20 checks without improvement, keeping the best weights.

Images of real surveys (an ALS or raster reference ground) are made by
:mod:`core.targets`; those of synthetic scenes by :func:`image_from_scene`.

Rotations are the exact ones of the cell grid (multiples of 90°, and the
mirror images): an arbitrary angle would resample ``uni`` and change the very
statistics the network learns from.
"""

from __future__ import annotations

import csv
import logging
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from core.config import PipelineConfig, is_count, is_number
from core.errors import EmptyDataError, ModelError, ParameterError
from core.progress import CancelCheck, Progress, ProgressCallback

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainingConfig:
    """Training settings; defaults are the paper's (2.1.3).

    Attributes
    ----------
    learning_rate : float
        Initial learning rate (1e-4).
    drop_factor, drop_period : float, int
        Piecewise schedule: multiply the rate by ``drop_factor`` every
        ``drop_period`` epochs (0.8, 10).
    l2 : float
        L2 regularisation of the weights (2e-4); biases are not regularised,
        as MATLAB's default ``BiasL2Factor`` of 0 does.
    batch_size : int
        Mini-batch size (128).
    max_epochs : int
        Upper bound on epochs (400).
    validation_frequency : int
        Iterations between validations (50).
    patience : int
        Validations without improvement before stopping (20).
    validation_spacing : float
        Grid of the fixed validation crops (15 m).
    crops_per_image : int
        Random crops drawn per training image per epoch (1 in the paper, which
        had about 4100 images; more make an epoch of a small set comparable).
    squared_gradient_decay : float
        RMSprop's decay of the squared-gradient average (MATLAB's 0.9).
    epsilon : float
        RMSprop's denominator offset (MATLAB's 1e-8).
    max_redraws : int
        Draws of an incomplete crop before the image is skipped for this turn.
    base_width : int
        Filters of the first encoder stage (64 in the paper).
    crop_cells : int
        Side of the training crops' input (the paper's 204, which gives the
        20 × 20 cells of one node square). The network is fully
        convolutional, so a larger valid side (16·m + 12, e.g. 396) trains on
        ``crop_cells − 184`` cells a side at once: 112 times the supervised
        cells for about 4 times the arithmetic of a 204 crop. Validation
        always uses 204 crops, the patches inference runs.
    precision : str
        ``"fp32"``, ``"bf16"`` (autocast) or ``"auto"`` (bf16 on a CUDA GPU
        with bf16 or a CPU with AMX, fp32 otherwise).
    device : str
        ``"auto"`` or a torch device string.
    seed : int
        Seed of weights, crops and rotations.
    """

    learning_rate: float = 1e-4
    drop_factor: float = 0.8
    drop_period: int = 10
    l2: float = 2e-4
    batch_size: int = 128
    max_epochs: int = 400
    validation_frequency: int = 50
    patience: int = 20
    validation_spacing: float = 15.0
    crops_per_image: int = 1
    squared_gradient_decay: float = 0.9
    epsilon: float = 1e-8
    max_redraws: int = 100
    base_width: int = 64
    crop_cells: int = 204
    precision: str = "auto"
    device: str = "auto"
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("learning_rate", "drop_factor", "validation_spacing", "epsilon"):
            value = getattr(self, name)
            if not (is_number(value) and math.isfinite(value) and value > 0):
                raise ParameterError(f"{name} must be a positive number, got {value!r}")
        for name in ("drop_period", "batch_size", "max_epochs", "validation_frequency",
                     "patience", "crops_per_image", "max_redraws", "base_width", "crop_cells"):
            value = getattr(self, name)
            if not (is_count(value) and value > 0):
                raise ParameterError(f"{name} must be a positive integer, got {value!r}")
        if not (is_number(self.l2) and is_number(self.squared_gradient_decay)
                and self.l2 >= 0 and 0 < self.squared_gradient_decay < 1):
            raise ParameterError(
                f"l2 must be >= 0 and squared_gradient_decay in (0, 1), got {self.l2!r} and "
                f"{self.squared_gradient_decay!r}")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ParameterError(f"precision must be auto, fp32 or bf16, got {self.precision!r}")


@dataclass(frozen=True)
class TrainingImage:
    """One training image: network input and target on the same 5 cm cells.

    Attributes
    ----------
    hdgauss : ndarray of float32
        Network input; ``NaN`` outside the area with data.
    target : ndarray of float32
        ``uni − reference`` (metres); ``NaN`` where no reference exists.
    name : str
        Where it came from, for logs.
    """

    hdgauss: np.ndarray
    target: np.ndarray
    name: str

    def __post_init__(self) -> None:
        if self.hdgauss.shape != self.target.shape or self.hdgauss.ndim != 2:
            raise ParameterError(
                f"{self.name}: input {self.hdgauss.shape} and target {self.target.shape} must be "
                "2-D rasters of one shape")


def loss_cells(target, max_correction: float):
    """Cells that count in the loss: a reference exists and ``|correction| <= max_correction``.

    Works on numpy arrays and torch tensors alike; ``NaN`` compares false.
    Cells beyond the limit (tall vegetation, 2.1.2) stay in the images so the
    crops around them remain complete.
    """
    return abs(target) <= max_correction


#: The pipeline parameters that shape a training image; the others (method,
#: ``ulim``, batch size, device, precision, node grid) do not.
IMAGE_PARAMETERS = ("cell_size", "sparse_cell", "opening_radius", "slope_thresh",
                    "gauss_size_cells", "gauss_sigma_cells", "patch_cells", "output_cells",
                    "max_correction")


def image_settings(config: PipelineConfig) -> dict:
    """The parameters of ``config`` that training images depend on (for cache keys)."""
    return {name: getattr(config, name) for name in IMAGE_PARAMETERS}


def image_from_rasters(uni, reference: np.ndarray, config: PipelineConfig,
                       name: str, support: np.ndarray | None = None) -> TrainingImage:
    """Build a training image from a raw ``uni`` and a reference ground.

    The input is made exactly as inference makes it
    (:func:`core.smoothing.network_input`); the target is the cleaned ``uni``
    minus the reference.

    Parameters
    ----------
    uni : Raster
        Lowest point per cell, ``NaN`` where empty.
    reference : ndarray
        Reference ground on the same cells; ``NaN`` where unknown.
    config : PipelineConfig
    name : str
    support : ndarray of bool, optional
        Cells with data; input outside it is set to ``NaN`` so crops there are
        redrawn.
    """
    from core.smoothing import network_input

    prepared = network_input(uni, config)
    x = prepared.hdgauss
    target = (np.asarray(prepared.clean.values, dtype=np.float64) - reference).astype(np.float32)
    if support is not None:
        x = np.where(support, x, np.float32(np.nan))
    return TrainingImage(x, target, name)


def image_from_scene(spec, epoch: int, config: PipelineConfig) -> TrainingImage:
    """A training image of one epoch of a synthetic scene, with its exact ground.

    The reference is the scene's true ground at the cell centres, which is what
    a perfect ALS reference interpolated onto the cells would give.
    """
    from core.synthetic import Scene

    scene = Scene(spec)
    return image_from_points(scene.points(epoch), lambda x, y: scene.ground(x, y, epoch),
                             spec.bounds, config, f"seed {spec.seed} epoch {epoch}")


def image_from_points(points, ground, bounds, config: PipelineConfig,
                      name: str) -> TrainingImage:
    """A training image of a cloud whose exact ground is known (a synthetic world).

    ``points`` is ``(x, y, z)``, ``ground(x, y)`` the true ground at any
    coordinates, ``bounds`` the extent of the data ``(xmin, ymin, xmax, ymax)``.
    The cloud is gridded and cleaned as the pipeline does; the reference is the
    ground at the cell centres, input outside ``bounds`` is ``NaN``.
    """
    from core.grid import GridSpec
    from core.gridding import grid_lowest

    grid = GridSpec.covering(*bounds, config.cell_size, align=config.sparse_cell)
    uni = grid_lowest([points], grid)
    cols = (grid.col0 + np.arange(grid.ncols) + 0.5) * grid.res
    rows = (grid.row0 - np.arange(grid.nrows) + 0.5) * grid.res
    cx, cy = np.meshgrid(cols, rows)
    reference = ground(cx.ravel(), cy.ravel()).reshape(grid.shape)
    inside = (cx >= bounds[0]) & (cx <= bounds[2]) & (cy >= bounds[1]) & (cy <= bounds[3])
    return image_from_rasters(uni.z, reference, config, name, inside)


def _scene_images(args) -> list[TrainingImage]:
    spec, config = args
    return [image_from_scene(spec, epoch, config) for epoch in (1, 2)]


def synthetic_images(specs, config: PipelineConfig, workers: int = 1,
                     progress: Progress | None = None) -> list[TrainingImage]:
    """Both epochs of every scene in ``specs`` as training images, in parallel processes."""
    progress = progress or Progress()
    images: list[TrainingImage] = []
    jobs = [(spec, config) for spec in specs]
    if workers <= 1:
        results = map(_scene_images, jobs)
    else:
        pool = ProcessPoolExecutor(max_workers=workers)
        results = pool.map(_scene_images, jobs)
    try:
        for i, pair in enumerate(results, start=1):
            images.extend(pair)
            progress.step(i / len(jobs), f"training images: {i} of {len(jobs)} scenes")
    finally:
        if workers > 1:
            pool.shutdown(cancel_futures=True)
    return images


def save_images(path: Path, images: list[TrainingImage]) -> None:
    """Store images in one ``.npz`` (written to a temporary name, then renamed)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial.npz")
    arrays = {}
    for i, im in enumerate(images):
        arrays[f"x{i}"], arrays[f"t{i}"] = im.hdgauss, im.target
    arrays["names"] = np.array([im.name for im in images])
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def load_images(path: Path) -> list[TrainingImage]:
    """Images stored by :func:`save_images`."""
    with np.load(path) as data:
        names = data["names"]
        return [TrainingImage(data[f"x{i}"], data[f"t{i}"], str(n)) for i, n in enumerate(names)]


def _dihedral(a: np.ndarray, k: int) -> np.ndarray:
    """One of the 8 exact grid rotations/reflections of the last two axes."""
    if k >= 4:
        a = a[..., ::-1]
    return np.rot90(a, k % 4, axes=(-2, -1))


class CropSampler:
    """Draws complete training crops with random grid rotations.

    Parameters
    ----------
    images : list of TrainingImage
    config : PipelineConfig
        Patch and output sizes, ``max_correction``.
    max_redraws : int
        Attempts per crop before giving up on an image for this draw.
    """

    def __init__(self, images: list[TrainingImage], config: PipelineConfig,
                 max_redraws: int) -> None:
        self.images = [im for im in images if min(im.hdgauss.shape) >= config.patch_cells]
        if not self.images:
            raise EmptyDataError(
                f"no training image is at least {config.patch_cells} cells on each side")
        self.patch = config.patch_cells
        self.out = config.output_cells
        self.max_correction = config.max_correction
        self.max_redraws = max_redraws

    def crop(self, image: TrainingImage, r: int, c: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Input window at ``(r, c)`` and its central target, or ``None`` if incomplete."""
        x = image.hdgauss[r:r + self.patch, c:c + self.patch]
        o = (self.patch - self.out) // 2
        t = image.target[r + o:r + o + self.out, c + o:c + o + self.out]
        if not (np.isfinite(x).all() and np.isfinite(t).all()):
            return None
        return x, t

    def draw(self, rng: np.random.Generator, which: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """One crop from each image index in ``which``, rotated at random.

        Returns inputs ``(n, 1, patch, patch)`` and targets ``(n, out, out)``;
        images that gave no complete crop are left out.
        """
        xs, ts = [], []
        for i in which:
            im = self.images[i]
            h, w = im.hdgauss.shape
            for _ in range(self.max_redraws):
                got = self.crop(im, int(rng.integers(0, h - self.patch + 1)),
                                int(rng.integers(0, w - self.patch + 1)))
                if got is not None:
                    k = int(rng.integers(0, 8))
                    xs.append(_dihedral(got[0], k))
                    ts.append(_dihedral(got[1], k))
                    break
        if not xs:
            return (np.zeros((0, 1, self.patch, self.patch), np.float32),
                    np.zeros((0, self.out, self.out), np.float32))
        return (np.ascontiguousarray(np.stack(xs)[:, None], dtype=np.float32),
                np.ascontiguousarray(np.stack(ts), dtype=np.float32))

    def grid_crops(self, spacing_cells: int) -> tuple[np.ndarray, np.ndarray]:
        """Every complete crop on a fixed grid (the validation set), unrotated."""
        xs, ts = [], []
        for im in self.images:
            h, w = im.hdgauss.shape
            for r in range(0, h - self.patch + 1, spacing_cells):
                for c in range(0, w - self.patch + 1, spacing_cells):
                    got = self.crop(im, r, c)
                    if got is not None:
                        xs.append(got[0])
                        ts.append(got[1])
        if not xs:
            raise EmptyDataError("the validation images hold no complete crop")
        return np.stack(xs)[:, None].astype(np.float32), np.stack(ts).astype(np.float32)


def _autocast_dtype(precision: str, device):
    """bf16 where it is fast (AMX CPUs, bf16 GPUs), else ``None`` for fp32."""
    import torch

    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    if device.type == "cpu":
        try:
            with open("/proc/cpuinfo", encoding="ascii", errors="ignore") as f:
                return torch.bfloat16 if "amx_bf16" in f.read() else None
        except OSError:
            return None
    return None


@dataclass(frozen=True)
class TrainingResult:
    """Outcome of :func:`train`.

    Attributes
    ----------
    best_checkpoint : Path
        The best weights, as a checkpoint :func:`core.network.load_checkpoint` reads.
    best_validation_loss : float
    iterations, epochs : int
    stopped : str
        ``"patience"``, ``"max_epochs"`` or ``"cancelled"``.
    log_csv : Path
        Loss curves.
    """

    best_checkpoint: Path
    best_validation_loss: float
    iterations: int
    epochs: int
    stopped: str
    log_csv: Path


LOG_COLUMNS = ("iteration", "epoch", "learning_rate", "train_loss", "validation_loss",
               "validation_rmse_m", "validation_median_u_m", "elapsed_s")


def _validate(model, x: np.ndarray, t: np.ndarray, device, dtype, batch: int,
              max_correction: float):
    """Mean Eq. 7 loss, RMSE of the corrections and median u over the validation set."""
    import torch

    from core.network import heteroscedastic_loss

    model.eval()
    total, sq, n, us = 0.0, 0.0, 0, []
    with torch.inference_mode():
        for s in range(0, len(x), batch):
            xb = torch.from_numpy(x[s:s + batch]).to(device)
            tb = torch.from_numpy(t[s:s + batch]).to(device)
            with torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
                y = model(xb)
            y = y.float()
            mask = loss_cells(tb, max_correction)
            cells = int(mask.sum())
            total += float(heteroscedastic_loss(y, tb, mask)) * cells
            err = torch.where(mask, y[:, 0] - tb, torch.zeros_like(tb))
            sq += float((err ** 2).sum())
            n += cells
            us.append(torch.sqrt(torch.exp(y[:, 1][mask])).cpu().numpy())
    model.train()
    return total / max(n, 1), math.sqrt(sq / max(n, 1)), float(np.median(np.concatenate(us)))


def _initialise(model, path: Path, tconfig: TrainingConfig, config: PipelineConfig,
                device) -> dict:
    """Copy a checkpoint's weights into ``model``; return its identity for the record."""
    from core.network import expected_convention, load_checkpoint

    loaded = load_checkpoint(path, device=device, expect=expected_convention(config))
    width = loaded.architecture.get("base_width")
    if width != tconfig.base_width:
        raise ModelError(
            f"{path}: the checkpoint has base width {width}, training expects "
            f"{tconfig.base_width}; pass --base-width {width}")
    model.load_state_dict(loaded.model.state_dict())
    return {"path": str(path), **loaded.identity}


def train(train_images: list[TrainingImage], validation_images: list[TrainingImage],
          out_dir: Path, tconfig: TrainingConfig | None = None,
          config: PipelineConfig | None = None, *, resume: bool = False,
          init: Path | None = None, metadata: dict | None = None, progress: ProgressCallback | None = None,
          cancelled: CancelCheck | None = None) -> TrainingResult:
    """Train a U-Net with the paper's procedure.

    Parameters
    ----------
    train_images, validation_images : list of TrainingImage
    out_dir : Path
        Receives ``best.pt`` (the best weights), ``last.pt`` (resumable state)
        and ``log.csv`` (loss curves).
    tconfig : TrainingConfig, optional
    config : PipelineConfig, optional
        The pipeline the model will serve (sizes, ``max_correction``).
    resume : bool
        Continue from ``out_dir/last.pt``.
    init : Path, optional
        Start from the weights of this checkpoint (fine-tuning, e.g. the
        shipped model on real data) instead of a random initialisation; the
        optimiser, schedule and stopping rule start afresh. Its base width
        must be ``tconfig.base_width``.
    metadata : dict, optional
        Extra training facts stored in the checkpoint (data, seeds, command).
    progress, cancelled : callable, optional
        Reported per iteration; a cancel stops after saving the state.
    """
    import torch

    from core.network import UNet, heteroscedastic_loss, save_checkpoint, select_device

    tconfig = tconfig or TrainingConfig()
    config = config or PipelineConfig()
    prog = Progress.of(progress, cancelled)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    device = select_device(tconfig.device)
    dtype = _autocast_dtype(tconfig.precision, device)

    from core.network import output_size

    crops = config.replace(patch_cells=tconfig.crop_cells,
                           output_cells=output_size(tconfig.crop_cells))
    sampler = CropSampler(train_images, crops, tconfig.max_redraws)
    spacing = max(1, round(tconfig.validation_spacing / config.cell_size))
    vx, vt = CropSampler(validation_images, config, 1).grid_crops(spacing)
    log.info("%d training images, %d validation crops, device %s, %s", len(sampler.images),
             len(vx), device, "bf16" if dtype is not None else "fp32")

    torch.manual_seed(tconfig.seed)
    # channels_last lets oneDNN use its fastest convolution kernels on the CPU.
    model = UNet(base_width=tconfig.base_width).to(device, memory_format=torch.channels_last)
    initialised_from = None
    if init is not None and not resume:
        initialised_from = _initialise(model, Path(init), tconfig, config, device)
    decay = [p for n, p in model.named_parameters() if not n.endswith("bias")]
    no_decay = [p for n, p in model.named_parameters() if n.endswith("bias")]
    optimizer = torch.optim.RMSprop(
        [{"params": decay, "weight_decay": tconfig.l2}, {"params": no_decay, "weight_decay": 0.0}],
        lr=tconfig.learning_rate, alpha=tconfig.squared_gradient_decay, eps=tconfig.epsilon)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, tconfig.drop_period,
                                                gamma=tconfig.drop_factor)
    rng = np.random.default_rng(tconfig.seed)
    state = {"epoch": 0, "iteration": 0, "best": math.inf, "bad_checks": 0, "elapsed": 0.0,
             "initialised_from": initialised_from}
    log_path = out_dir / "log.csv"
    last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"
    if resume:
        saved = torch.load(last_path, map_location=device, weights_only=False)
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        rng.bit_generator.state = saved["rng"]
        torch.set_rng_state(saved["torch_rng"])
        state = saved["state"]
        # Provenance outlives the interruption: what the run started from, and where it resumed.
        initialised_from = state.get("initialised_from")
        state["resumed_at"] = [*state.get("resumed_at", []), state["iteration"]]
        log.info("resumed at epoch %d, iteration %d", state["epoch"], state["iteration"])
    elif log_path.exists():
        log_path.unlink()
    new_log = not log_path.exists()
    log_file = open(log_path, "a", newline="", encoding="utf-8")
    writer = csv.writer(log_file)
    if new_log:
        writer.writerow(LOG_COLUMNS)
    training_meta = {"config": asdict(tconfig), "pipeline": config.to_dict(),
                     "train_images": len(sampler.images), "validation_crops": int(len(vx)),
                     "precision": "bf16" if dtype is not None else "fp32",
                     **({"initialised_from": initialised_from} if initialised_from else {}),
                     **({"resumed_at": state["resumed_at"]} if state.get("resumed_at") else {}),
                     **(metadata or {})}

    def save_last() -> None:
        tmp = last_path.with_name("last.pt.partial")
        torch.save({"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(), "rng": rng.bit_generator.state,
                    "torch_rng": torch.get_rng_state(), "state": state}, tmp)
        os.replace(tmp, last_path)

    model.train()
    stopped = "max_epochs"
    running, seen = 0.0, 0
    t0 = time.perf_counter() - state["elapsed"]
    try:
        while state["epoch"] < tconfig.max_epochs and stopped == "max_epochs":
            order = np.concatenate([rng.permutation(len(sampler.images))
                                    for _ in range(tconfig.crops_per_image)])
            for s in range(0, len(order), tconfig.batch_size):
                xb, tb = sampler.draw(rng, order[s:s + tconfig.batch_size])
                if not len(xb):
                    continue
                x = torch.from_numpy(xb).to(device, memory_format=torch.channels_last)
                t = torch.from_numpy(tb).to(device)
                with torch.autocast(device.type, dtype=dtype or torch.float32,
                                    enabled=dtype is not None):
                    y = model(x)
                loss = heteroscedastic_loss(y.float(), t, loss_cells(t, config.max_correction))
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                state["iteration"] += 1
                running += float(loss.detach())
                seen += 1
                it = state["iteration"]
                prog.step(min(state["epoch"] / tconfig.max_epochs, 1.0),
                          f"training: epoch {state['epoch'] + 1}, iteration {it}, "
                          f"loss {running / seen:.4f}")
                if it % tconfig.validation_frequency == 0:
                    vloss, vrmse, vu = _validate(model, vx, vt, device, dtype, tconfig.batch_size,
                                                 config.max_correction)
                    state["elapsed"] = time.perf_counter() - t0
                    writer.writerow([it, state["epoch"] + 1, scheduler.get_last_lr()[0],
                                     running / max(seen, 1), vloss, vrmse, vu,
                                     round(state["elapsed"], 1)])
                    log_file.flush()
                    log.info("iteration %d: train %.4f, validation %.4f (rmse %.3f m, u %.3f m)",
                             it, running / max(seen, 1), vloss, vrmse, vu)
                    running, seen = 0.0, 0
                    if vloss < state["best"]:
                        state["best"], state["bad_checks"] = vloss, 0
                        save_checkpoint(best_path, model, overwrite=True, training={
                            **training_meta, "iteration": it, "epoch": state["epoch"] + 1,
                            "validation_loss": vloss, "validation_rmse_m": vrmse})
                    else:
                        state["bad_checks"] += 1
                        if state["bad_checks"] >= tconfig.patience:
                            stopped = "patience"
                            break
                    save_last()
            else:
                state["epoch"] += 1
                scheduler.step()
                save_last()
    except BaseException as exc:
        from core.errors import CancelledError

        if isinstance(exc, (CancelledError, KeyboardInterrupt)):
            stopped = "cancelled"
            state["elapsed"] = time.perf_counter() - t0
            save_last()
            if isinstance(exc, KeyboardInterrupt):
                raise
        else:
            raise
    finally:
        log_file.close()
    if not best_path.exists():
        raise EmptyDataError(
            f"training stopped ({stopped}) before the first validation at iteration "
            f"{tconfig.validation_frequency}; no model was saved")
    return TrainingResult(best_path, state["best"], state["iteration"], state["epoch"], stopped,
                          log_path)
