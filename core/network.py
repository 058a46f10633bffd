"""The heteroscedastic U-Net of section 2.1.3, its loss (Equation 7) and its checkpoints.

The network reproduces MATLAB's ``unetLayers(inputSize, 2, 'EncoderDepth', 4,
'NumFirstEncoderFilters', 64, 'ConvolutionPadding', 'valid')`` with the softmax
and pixel-classification layers removed, which is what the paper trained:

* encoder stage ``i`` (``i = 1 .. depth``): two 3×3 valid convolutions with
  ReLU and ``base_width · 2**(i-1)`` filters, then 2×2 max pooling, stride 2.
  The last stage applies dropout after its second ReLU, before pooling;
* bridge: two 3×3 valid convolutions with ReLU and ``base_width · 2**depth``
  filters, then dropout;
* decoder stage ``j`` (``j = 1 .. depth``): a 2×2 stride-2 transposed
  convolution with ReLU that halves the channels, concatenation with the
  centre-cropped output of encoder stage ``depth - j + 1``, then two 3×3 valid
  convolutions with ReLU;
* a final 1×1 convolution to two channels with no activation: channel 0 is the
  elevation correction ``y1`` in metres, channel 1 is ``y2 = ln σ²`` in m², so
  the uncertainty is ``u = sqrt(exp(y2))`` (Equation 8).

Two details follow MATLAB's ``unetLayers.m`` source rather than the usual
PyTorch U-Nets; they matter for loading MATLAB-trained weights and for
training, not for a model trained here:

* the depth concatenation takes the up-sampled decoder features first
  (``in1``) and the cropped encoder features second (``in2``), so decoder
  ``conv1`` weights see ``[up, skip]`` along the channel axis;
* the skip connection of the last encoder stage leaves from its second ReLU,
  before the dropout (MATLAB connects ``Encoder-Stage-4-ReLU-2`` to the crop
  layer; the dropout sits in series before the pooling only).

With valid convolutions the network maps an ``n × n`` input to
``(n - 184) × (n - 184)`` at depth 4, and ``n`` must be ``16·m + 12`` with
``n >= 188`` so that every pooling sees an even size: 204 → 20, 396 → 212.
In general the shrink is ``4·(3·2**depth - 2)`` and ``n - 4·(2**depth - 1)``
must be a multiple of ``2**depth``. At base width 64 the net has 31,030,658
learnables ("over 31 million", 2.1.3).

The network has no input normalisation. MATLAB's ``unetLayers`` builds its
``imageInputLayer`` with the default ``'zerocenter'`` normalisation, which
subtracts the training set's mean image; a converter of MATLAB weights must
fold that mean into the input (or into ``encoder.stage1.conv1``'s bias where
the mean image is constant).

Importing this module imports torch; modules that do not run the network
should not import it.
"""

from __future__ import annotations

import hashlib
import io
import logging
import math
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from core.config import PipelineConfig, is_count, is_number
from core.errors import ModelError, OutputError, ParameterError

__all__ = [
    "ARCHITECTURE_NAME",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_FORMAT_VERSION",
    "LoadedModel",
    "UNet",
    "count_learnables",
    "default_input_convention",
    "expected_convention",
    "heteroscedastic_loss",
    "input_size",
    "load_checkpoint",
    "output_size",
    "save_checkpoint",
    "select_device",
]

logger = logging.getLogger(__name__)

#: Name recorded in a checkpoint's architecture; nothing else is loadable.
ARCHITECTURE_NAME = "unet-matlab-valid"
#: Value of a checkpoint's ``format`` key.
CHECKPOINT_FORMAT = "subsidence-unet-checkpoint"
#: Version of the checkpoint layout this module writes and reads.
CHECKPOINT_FORMAT_VERSION = 1

_ARCHITECTURE_KEYS = ("name", "base_width", "depth", "in_channels", "out_channels",
                      "input_size", "output_size")
_CONV_SHRINK = 2  # a 3×3 valid convolution removes one cell on each side


# --------------------------------------------------------------------------- sizes

def _output_or_none(n: int, depth: int) -> int | None:
    """Walk ``n`` through the network; None where a layer cannot take it."""
    size = n
    for _ in range(depth):
        size -= 2 * _CONV_SHRINK
        # MATLAB's unetLayers demands an even map before every 2×2 pooling, so
        # that the decoder's up-sampling lines up with the cropped skip.
        if size < 2 or size % 2:
            return None
        size //= 2
    size -= 2 * _CONV_SHRINK
    if size < 1:
        return None
    for _ in range(depth):
        size = 2 * size - 2 * _CONV_SHRINK
        if size < 1:
            return None
    return size


def _check_depth(depth: int) -> None:
    if not is_count(depth) or depth < 1:
        raise ParameterError(f"depth must be a positive integer, got {depth!r}")


def _nearest_valid(n: int, depth: int) -> list[int]:
    """Valid input sizes next to ``n``: the one below (if any) and the one above."""
    period = 2 ** depth
    found = []
    for k in range(n - 1, max(n - period, 0), -1):
        if _output_or_none(k, depth) is not None:
            found.append(k)
            break
    k = n + 1
    while _output_or_none(k, depth) is None:
        k += 1
    found.append(k)
    return found


def output_size(n: int, depth: int = 4) -> int:
    """Side of the network output for an input of side ``n``.

    Parameters
    ----------
    n : int
        Input side in cells (each spatial axis is checked on its own).
    depth : int, optional
        Encoder depth (4 in the paper).

    Returns
    -------
    int
        Output side, ``n - 4·(3·2**depth - 2)`` (``n - 184`` at depth 4).

    Raises
    ------
    ParameterError
        If ``n`` is not a valid input side; the message names the nearest
        valid sides.
    """
    _check_depth(depth)
    if not is_count(n):
        raise ParameterError(f"input size must be an integer, got {n!r}")
    out = _output_or_none(n, depth)
    if out is None:
        period = 2 ** depth
        offset = 2 * _CONV_SHRINK * (period - 1) % period
        smallest = _nearest_valid(1, depth)[-1]
        nearest = " or ".join(str(k) for k in _nearest_valid(max(n, 1), depth))
        raise ParameterError(
            f"input size {n} is not valid for the depth-{depth} U-Net with valid "
            f"convolutions (sizes are {period}·m + {offset}, at least {smallest}); "
            f"nearest valid: {nearest}")
    return out


def input_size(out: int, depth: int = 4) -> int:
    """Input side that gives an output of side ``out``; the inverse of :func:`output_size`.

    Parameters
    ----------
    out : int
        Wanted output side in cells.
    depth : int, optional
        Encoder depth (4 in the paper).

    Returns
    -------
    int
        Input side, ``out + 4·(3·2**depth - 2)`` (``out + 184`` at depth 4).

    Raises
    ------
    ParameterError
        If no input gives that output (at depth 4, outputs are ``16·m + 4``);
        the message names the nearest possible outputs.
    """
    _check_depth(depth)
    if not is_count(out) or out < 1:
        raise ParameterError(f"output size must be a positive integer, got {out!r}")
    shrink = 2 * _CONV_SHRINK * (3 * 2 ** depth - 2)
    n = out + shrink
    if _output_or_none(n, depth) is None:
        nearest = " or ".join(str(k - shrink) for k in _nearest_valid(n, depth)
                              if k - shrink >= 1)
        raise ParameterError(
            f"output size {out} cannot be produced by the depth-{depth} U-Net with "
            f"valid convolutions; nearest possible: {nearest}")
    return n


# ------------------------------------------------------------------------- network

def _conv3(in_channels: int, out_channels: int) -> nn.Conv2d:
    return nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=0)


def _centre_crop(x: Tensor, height: int, width: int) -> Tensor:
    """Centre crop like MATLAB's ``crop2dLayer('centercrop')``."""
    top = (x.shape[-2] - height) // 2
    left = (x.shape[-1] - width) // 2
    return x[..., top:top + height, left:left + width]


class _EncoderStage(nn.Module):
    """Two 3×3 valid convolutions with ReLU, optional dropout, 2×2 max pooling.

    ``forward`` returns ``(pooled, skip)``; the skip leaves after the second
    ReLU, before the dropout, as in MATLAB's ``unetLayers``.
    """

    def __init__(self, in_channels: int, channels: int, dropout: float | None) -> None:
        super().__init__()
        self.conv1 = _conv3(in_channels, channels)
        self.conv2 = _conv3(channels, channels)
        self.dropout = nn.Dropout(dropout) if dropout is not None else nn.Identity()

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        x = F.relu(self.conv1(x))
        skip = F.relu(self.conv2(x))
        return F.max_pool2d(self.dropout(skip), kernel_size=2, stride=2), skip


class _Bridge(nn.Module):
    """Two 3×3 valid convolutions with ReLU, then dropout."""

    def __init__(self, in_channels: int, channels: int, dropout: float) -> None:
        super().__init__()
        self.conv1 = _conv3(in_channels, channels)
        self.conv2 = _conv3(channels, channels)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(self.conv1(x))
        return self.dropout(F.relu(self.conv2(x)))


class _DecoderStage(nn.Module):
    """Up-convolution with ReLU, concatenation ``[up, cropped skip]``, two convolutions."""

    def __init__(self, in_channels: int, channels: int) -> None:
        super().__init__()
        self.upconv = nn.ConvTranspose2d(in_channels, channels, kernel_size=2, stride=2)
        self.conv1 = _conv3(2 * channels, channels)
        self.conv2 = _conv3(channels, channels)

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        up = F.relu(self.upconv(x))
        x = torch.cat([up, _centre_crop(skip, up.shape[-2], up.shape[-1])], dim=1)
        x = F.relu(self.conv1(x))
        return F.relu(self.conv2(x))


class UNet(nn.Module):
    """MATLAB ``unetLayers`` U-Net with valid convolutions and a 2-channel linear head.

    Submodules are named for mapping layers from other frameworks (see
    :meth:`matlab_layer_names`): ``encoder.stage{i}.conv{1,2}``,
    ``bridge.conv{1,2}``, ``decoder.stage{j}.upconv`` and
    ``decoder.stage{j}.conv{1,2}``, and ``final``.

    Parameters
    ----------
    base_width : int, optional
        Filters of the first encoder stage (64 in the paper); stage ``i`` has
        ``base_width · 2**(i-1)`` and the bridge ``base_width · 2**depth``.
    depth : int, optional
        Encoder (and decoder) depth, 4 in the paper.
    in_channels : int, optional
        Input channels (1: ``hdgauss``).
    out_channels : int, optional
        Output channels (2: correction and log-variance).
    dropout : float, optional
        Dropout probability after the last encoder stage and after the bridge,
        in ``[0, 1)``; active only in training mode.

    Raises
    ------
    ParameterError
        If a width, depth or channel count is not a positive integer, or the
        dropout probability is outside ``[0, 1)``.

    Notes
    -----
    Weights are He-normal and biases zero, the initialisers ``unetLayers`` uses.
    """

    def __init__(self, base_width: int = 64, depth: int = 4, in_channels: int = 1,
                 out_channels: int = 2, dropout: float = 0.5) -> None:
        super().__init__()
        for name, value in (("base_width", base_width), ("in_channels", in_channels),
                            ("out_channels", out_channels)):
            if not is_count(value) or value < 1:
                raise ParameterError(f"{name} must be a positive integer, got {value!r}")
        _check_depth(depth)
        if not (is_number(dropout) and 0 <= dropout < 1):
            raise ParameterError(f"dropout must be a probability in [0, 1), got {dropout!r}")
        self.base_width = base_width
        self.depth = depth
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.dropout = float(dropout)

        self.encoder = nn.ModuleDict()
        channels_in = in_channels
        for i in range(1, depth + 1):
            channels = base_width * 2 ** (i - 1)
            self.encoder[f"stage{i}"] = _EncoderStage(
                channels_in, channels, self.dropout if i == depth else None)
            channels_in = channels
        self.bridge = _Bridge(channels_in, base_width * 2 ** depth, self.dropout)
        self.decoder = nn.ModuleDict()
        channels_in = base_width * 2 ** depth
        for j in range(1, depth + 1):
            channels = channels_in // 2
            self.decoder[f"stage{j}"] = _DecoderStage(channels_in, channels)
            channels_in = channels
        self.final = nn.Conv2d(channels_in, out_channels, kernel_size=1)

        for module in self.modules():
            if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(module.weight, nonlinearity="relu")
                nn.init.zeros_(module.bias)

    def forward(self, x: Tensor) -> Tensor:
        """Predict corrections and log-variances.

        Parameters
        ----------
        x : Tensor
            ``(N, in_channels, H, W)`` input; ``H`` and ``W`` must be valid
            input sizes (see :func:`output_size`).

        Returns
        -------
        Tensor
            ``(N, out_channels, H - s, W - s)`` with ``s = 184`` at depth 4;
            channel 0 is the correction (m), channel 1 is ``ln σ²`` (m²).

        Raises
        ------
        ParameterError
            If ``x`` is not 4-D, has the wrong channel count, or an invalid size.
        """
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ParameterError(
                f"network input must have shape (N, {self.in_channels}, H, W), got "
                f"{tuple(x.shape)}")
        output_size(int(x.shape[-2]), self.depth)
        output_size(int(x.shape[-1]), self.depth)
        skips = []
        for stage in self.encoder.values():
            x, skip = stage(x)
            skips.append(skip)
        x = self.bridge(x)
        for stage, skip in zip(self.decoder.values(), reversed(skips)):
            x = stage(x, skip)
        return self.final(x)

    def output_size(self, n: int) -> int:
        """Output side for input side ``n`` at this network's depth; see :func:`output_size`."""
        return output_size(n, self.depth)

    def input_size(self, out: int) -> int:
        """Input side giving output side ``out`` at this depth; see :func:`input_size`."""
        return input_size(out, self.depth)

    def architecture(self, patch_cells: int = 204) -> dict:
        """Plain description of the network, as recorded in a checkpoint.

        Parameters
        ----------
        patch_cells : int, optional
            Side of the patches the network is meant for (2.1.3: 204).

        Returns
        -------
        dict
            ``name``, ``base_width``, ``depth``, ``in_channels``,
            ``out_channels``, ``dropout``, ``input_size`` and ``output_size``.

        Raises
        ------
        ParameterError
            If ``patch_cells`` is not a valid input size.
        """
        return {"name": ARCHITECTURE_NAME, "base_width": self.base_width, "depth": self.depth,
                "in_channels": self.in_channels, "out_channels": self.out_channels,
                "dropout": self.dropout, "input_size": patch_cells,
                "output_size": self.output_size(patch_cells)}

    def matlab_layer_names(self) -> dict[str, str]:
        """Map each learnable submodule to the ``unetLayers`` layer it replaces.

        Returns
        -------
        dict of str to str
            Submodule name (a ``state_dict`` key prefix, e.g.
            ``"decoder.stage1.upconv"``) to MATLAB layer name (e.g.
            ``"Decoder-Stage-1-UpConv"``), in ``state_dict`` order.

        Notes
        -----
        Decoder ``conv1`` input channels are ``[up-sampled, cropped skip]``,
        matching MATLAB's ``DepthConcatenation/in1`` and ``/in2``.
        """
        names = {}
        for i in range(1, self.depth + 1):
            for k in (1, 2):
                names[f"encoder.stage{i}.conv{k}"] = f"Encoder-Stage-{i}-Conv-{k}"
        for k in (1, 2):
            names[f"bridge.conv{k}"] = f"Bridge-Conv-{k}"
        for j in range(1, self.depth + 1):
            names[f"decoder.stage{j}.upconv"] = f"Decoder-Stage-{j}-UpConv"
            for k in (1, 2):
                names[f"decoder.stage{j}.conv{k}"] = f"Decoder-Stage-{j}-Conv-{k}"
        names["final"] = "Final-ConvolutionLayer"
        return names


def count_learnables(model: nn.Module) -> int:
    """Number of learnable values (weights and biases) of ``model``.

    Parameters
    ----------
    model : torch.nn.Module
        Any module.

    Returns
    -------
    int
        Total elements of all parameters, frozen or not, as MATLAB's
        "learnables" count them.
    """
    return sum(p.numel() for p in model.parameters())


# ---------------------------------------------------------------------------- loss

def heteroscedastic_loss(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Heteroscedastic Gaussian negative log-likelihood, Equation 7.

    ``E = mean(0.5·y2 + 0.5·(y1 - T)² / exp(y2))`` over examples and cells.

    Parameters
    ----------
    pred : Tensor
        ``(N, 2, H, W)`` network output: ``y1`` (correction) and ``y2``
        (``ln σ²``).
    target : Tensor
        ``(N, H, W)`` or ``(N, 1, H, W)`` reference corrections ``T``.
    mask : Tensor of bool, optional
        Same shape as ``target``; True marks cells that count. Excluded cells
        may hold NaN: they are replaced before any arithmetic, so neither the
        value nor the gradient sees them. The mean is then over the included
        cells of the whole batch (every included cell weighs the same). With
        no mask every cell counts, and a NaN target makes the loss NaN.

    Returns
    -------
    Tensor
        Scalar loss. With a mask that includes no cell it is 0 (with a zero
        gradient), so a batch of empty targets does not break training.

    Raises
    ------
    ParameterError
        If the shapes do not match or ``mask`` is not boolean.
    """
    if pred.ndim != 4 or pred.shape[1] != 2:
        raise ParameterError(f"pred must have shape (N, 2, H, W), got {tuple(pred.shape)}")
    cells = (pred.shape[0], *pred.shape[2:])

    def as_cells(t: Tensor, name: str) -> Tensor:
        if t.ndim == 4 and t.shape[1] == 1:
            t = t[:, 0]
        if tuple(t.shape) != cells:
            raise ParameterError(
                f"{name} must have shape {cells} (or with a channel axis of 1) to match "
                f"pred {tuple(pred.shape)}, got {tuple(t.shape)}")
        return t

    target = as_cells(target, "target").to(pred.dtype)
    y1, y2 = pred[:, 0], pred[:, 1]
    if mask is None:
        return (0.5 * y2 + 0.5 * (y1 - target) ** 2 * torch.exp(-y2)).mean()
    mask = as_cells(mask, "mask")
    if mask.dtype != torch.bool:
        raise ParameterError(f"mask must be a bool tensor, got {mask.dtype}")
    # Zeroing all three inputs makes an excluded cell's term exactly 0 with finite
    # partial derivatives; masking only the result would let NaN targets (or an
    # overflowing exp) turn the zero upstream gradient into NaN.
    zero = torch.zeros((), dtype=pred.dtype, device=pred.device)
    y1 = torch.where(mask, y1, zero)
    y2 = torch.where(mask, y2, zero)
    target = torch.where(mask, target, zero)
    terms = 0.5 * y2 + 0.5 * (y1 - target) ** 2 * torch.exp(-y2)
    return terms.sum() / mask.sum().clamp(min=1)


# ------------------------------------------------------------------------- devices

def _available_devices() -> list[str]:
    names = ["cpu"]
    if torch.cuda.is_available():
        names += [f"cuda:{i}" for i in range(torch.cuda.device_count())]
    if torch.backends.mps.is_available():
        names.append("mps")
    return names


def select_device(name: str = "auto") -> torch.device:
    """The torch device to compute on.

    Parameters
    ----------
    name : str, optional
        ``"auto"`` picks CUDA, then Apple MPS, then the CPU; anything else is
        a torch device string such as ``"cpu"``, ``"cuda"`` or ``"cuda:1"``.

    Returns
    -------
    torch.device
        A device a tensor can be allocated on.

    Raises
    ------
    ParameterError
        If ``name`` is not a device string or the device is not available;
        the message lists the available devices.
    """
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as exc:
        raise ParameterError(
            f"device must be 'auto' or a torch device string, got {name!r}") from exc
    if device.type == "cpu":
        return device
    if device.type == "meta":
        raise ParameterError("device 'meta' holds no data and cannot run the network")
    try:
        # Allocating is the one check that holds for every backend and index.
        torch.empty(1, device=device)
    except (RuntimeError, AssertionError, ValueError) as exc:
        raise ParameterError(
            f"device {name!r} is not available here (available: "
            f"{', '.join(_available_devices())})") from exc
    return device


# --------------------------------------------------------------------- checkpoints

def expected_convention(config: PipelineConfig) -> dict:
    """The input-convention entries a run with ``config`` needs a model to match.

    Pass the result as ``expect`` to :func:`load_checkpoint`.

    Parameters
    ----------
    config : PipelineConfig
        The run's parameters.

    Returns
    -------
    dict
        ``cell_size``, ``patch_cells``, ``output_cells``, ``gauss_size_cells``
        and ``gauss_sigma_cells`` of ``config``.
    """
    return {"cell_size": config.cell_size, "patch_cells": config.patch_cells,
            "output_cells": config.output_cells, "gauss_size_cells": config.gauss_size_cells,
            "gauss_sigma_cells": config.gauss_sigma_cells}


def default_input_convention() -> dict:
    """The paper's input and output convention (2.1.1 and 2.1.3), as a new dict.

    Returns
    -------
    dict
        ``input`` (``"hdgauss = uni - gauss(uni)"``), ``units`` (``"m"``), the
        grid entries of :func:`expected_convention` for the default
        :class:`~core.config.PipelineConfig` (0.05 m cells, 204-cell patches,
        20-cell outputs, a 41-cell Gaussian with sigma 10 cells), ``channels``
        (``["correction_m", "log_variance_m2"]``) and ``correction_sign``
        (``"uni - ground"``: ground elevation is ``uni - correction``).
    """
    return {"input": "hdgauss = uni - gauss(uni)", "units": "m",
            **expected_convention(PipelineConfig()),
            "channels": ["correction_m", "log_variance_m2"],
            "correction_sign": "uni - ground"}


def _check_plain(value: object, where: str) -> None:
    """Refuse values that ``torch.load(weights_only=True)`` could not read back."""
    if value is None or isinstance(value, (str, bool, int, float)):
        return
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _check_plain(item, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise ParameterError(f"{where} has a non-string key {key!r}")
            _check_plain(item, f"{where}[{key!r}]")
        return
    raise ParameterError(
        f"{where} holds a {type(value).__name__}; checkpoints take only str, int, float, "
        "bool, None, list and dict")


@dataclass(frozen=True)
class LoadedModel:
    """A network read from a checkpoint, with what the checkpoint says about it.

    Attributes
    ----------
    model : UNet
        The network, on the requested device, in eval mode.
    architecture : dict
        ``name`` (``"unet-matlab-valid"``), ``base_width``, ``depth``,
        ``in_channels``, ``out_channels``, ``input_size``, ``output_size``
        (and ``dropout`` where recorded).
    input_convention : dict
        What the input means and how the output is read; see
        :func:`default_input_convention`.
    training : dict
        Whatever the trainer recorded (may be empty).
    identity : dict
        ``file`` (the file name) and ``sha256`` (hex digest of its bytes), for
        the run record.
    """

    model: UNet
    architecture: dict
    input_convention: dict
    training: dict
    identity: dict


def save_checkpoint(path: str | os.PathLike, model: UNet, *, training: dict | None = None,
                    input_convention: dict | None = None, overwrite: bool = False) -> dict:
    """Write ``model`` and its description to a checkpoint file.

    The file is a plain dict written by :func:`torch.save`: ``format``,
    ``format_version``, ``architecture``, ``state_dict`` (CPU tensors),
    ``input_convention`` and ``training``. It is written to a temporary file
    first and renamed, so a failed save leaves no partial checkpoint.

    Parameters
    ----------
    path : str or os.PathLike
        Destination file (``.pt`` by convention).
    model : UNet
        The network to save.
    training : dict, optional
        Training facts to keep (data, epochs, final loss, ...): plain str,
        int, float, bool, None, list and dict values only.
    input_convention : dict, optional
        Entries that differ from :func:`default_input_convention`; the others
        keep their defaults. Same value types as ``training``.
    overwrite : bool, optional
        Replace an existing file instead of refusing.

    Returns
    -------
    dict
        The identity :func:`load_checkpoint` will report: ``file`` and ``sha256``.

    Raises
    ------
    ParameterError
        If ``model`` is not a :class:`UNet`, a dict holds a value the loader
        cannot read back, or the convention's ``patch_cells`` and
        ``output_cells`` do not fit the network.
    OutputError
        If the file exists (and ``overwrite`` is False) or cannot be written.
    """
    if not isinstance(model, UNet):
        raise ParameterError(f"model must be a UNet, got {type(model).__name__}")
    convention = {**default_input_convention(), **(input_convention or {})}
    training = dict(training or {})
    _check_plain(convention, "input_convention")
    _check_plain(training, "training")
    patch = convention["patch_cells"]
    architecture = model.architecture(patch)
    if convention["output_cells"] != architecture["output_size"]:
        raise ParameterError(
            f"input_convention says output_cells={convention['output_cells']!r} but the "
            f"network maps {patch} cells to {architecture['output_size']}")
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "architecture": architecture,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "input_convention": convention,
        "training": training,
    }
    buffer = io.BytesIO()
    # Serialising to memory keeps the bytes independent of the file name, so the
    # digest below is exactly what load_checkpoint will compute.
    torch.save(payload, buffer)
    data = buffer.getvalue()
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputError(f"checkpoint {path} already exists; pass overwrite=True to replace it")
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        # os.open with mode 0o666 honours the umask, unlike tempfile.mkstemp's 0o600,
        # so the renamed checkpoint gets the permissions of any other output file.
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as exc:
        raise OutputError(f"cannot write checkpoint {path}: {exc.strerror or exc}") from exc
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"cannot write checkpoint {path}: {exc.strerror or exc}") from exc
    identity = {"file": path.name, "sha256": hashlib.sha256(data).hexdigest()}
    logger.info("saved checkpoint %s (sha256 %s)", path, identity["sha256"][:12])
    return identity


def _first_line(exc: BaseException, limit: int = 200) -> str:
    text = str(exc).strip().splitlines()
    text = text[0] if text else type(exc).__name__
    return text if len(text) <= limit else text[:limit - 1] + "…"


def _check_state(name: str, architecture: dict, model: UNet, state: object) -> None:
    """Raise ModelError naming the first tensor that does not fit ``model``."""
    if not isinstance(state, dict):
        raise ModelError(f"checkpoint {name} has no state_dict dict")
    label = f"base_width {architecture['base_width']}, depth {architecture['depth']}"
    expected = model.state_dict()
    for key, want in expected.items():
        got = state.get(key)
        if got is None:
            raise ModelError(f"checkpoint {name} lacks tensor {key!r} needed for {label}")
        if not isinstance(got, Tensor):
            raise ModelError(f"checkpoint {name}: {key!r} is not a tensor")
        if got.shape != want.shape:
            raise ModelError(
                f"checkpoint {name}: tensor {key!r} has shape {tuple(got.shape)} but "
                f"{label} needs {tuple(want.shape)}")
        if not got.is_floating_point() or not bool(torch.isfinite(got).all()):
            raise ModelError(f"checkpoint {name}: tensor {key!r} holds non-finite or "
                             "non-float values")
    extra = [key for key in state if key not in expected]
    if extra:
        raise ModelError(
            f"checkpoint {name} has tensor {extra[0]!r}, which {label} does not have")


def _same(a: object, b: object) -> bool:
    """Equality for convention values: floats to rounding, lists and tuples alike."""
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    numbers = (int, float)
    if (isinstance(a, numbers) and isinstance(b, numbers)
            and not isinstance(a, bool) and not isinstance(b, bool)):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
    return a == b


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu",
                    expect: dict | None = None) -> LoadedModel:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Parameters
    ----------
    path : str or os.PathLike
        The checkpoint file.
    device : str or torch.device, optional
        Where to put the model; a string goes through :func:`select_device`
        (so ``"auto"`` works).
    expect : dict, optional
        Input-convention entries the caller relies on, e.g.
        ``expected_convention(config)``; every one must be recorded in the
        checkpoint with the same value (floats compared to rounding).

    Returns
    -------
    LoadedModel
        The model in eval mode with its architecture, convention, training
        record and identity (file name and SHA-256 of the file's bytes).

    Raises
    ------
    ModelError
        If the file is missing or unreadable, is not a torch file or not a
        checkpoint of this format and version, its architecture is incomplete
        or invalid, its tensors do not fit that architecture (the message names
        the first tensor and both shapes), or its convention conflicts with
        ``expect`` (the message names the key and both values).
    ParameterError
        If ``device`` is not available.
    """
    path = Path(path)
    name = path.name
    target = select_device(device) if isinstance(device, str) else device
    if not path.is_file():
        raise ModelError(f"model checkpoint not found: {path}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ModelError(f"cannot read model checkpoint {path}: {exc.strerror or exc}") from exc
    digest = hashlib.sha256(data).hexdigest()
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch.load fails in many ways; all mean "unreadable"
        raise ModelError(
            f"{name} is not a readable torch checkpoint ({type(exc).__name__}: "
            f"{_first_line(exc)})") from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ModelError(f"{name} is a torch file but not a subsidence U-Net checkpoint")
    version = payload.get("format_version")
    if version != CHECKPOINT_FORMAT_VERSION:
        raise ModelError(f"checkpoint {name} has format version {version!r}; this version "
                         f"of subsidence reads version {CHECKPOINT_FORMAT_VERSION}")
    architecture = payload.get("architecture")
    if not isinstance(architecture, dict):
        raise ModelError(f"checkpoint {name} has no architecture dict")
    missing = [key for key in _ARCHITECTURE_KEYS if key not in architecture]
    if missing:
        raise ModelError(f"checkpoint {name} architecture lacks {', '.join(missing)}")
    if architecture["name"] != ARCHITECTURE_NAME:
        raise ModelError(f"checkpoint {name} holds architecture {architecture['name']!r}, "
                         f"not {ARCHITECTURE_NAME!r}")
    try:
        model = UNet(base_width=architecture["base_width"], depth=architecture["depth"],
                     in_channels=architecture["in_channels"],
                     out_channels=architecture["out_channels"],
                     dropout=architecture.get("dropout", 0.5))
        sizes_fit = model.output_size(architecture["input_size"]) == architecture["output_size"]
    except ParameterError as exc:
        raise ModelError(f"checkpoint {name} has an invalid architecture: {exc}") from exc
    if not sizes_fit:
        raise ModelError(
            f"checkpoint {name} says input_size {architecture['input_size']} gives "
            f"output_size {architecture['output_size']}, but the network gives "
            f"{model.output_size(architecture['input_size'])}")
    state = payload.get("state_dict")
    _check_state(name, architecture, model, state)
    model.load_state_dict(state)

    convention = payload.get("input_convention")
    training = payload.get("training", {})
    if not isinstance(convention, dict) or not isinstance(training, dict):
        raise ModelError(f"checkpoint {name} lacks its input_convention or training dict")
    for key, want in (expect or {}).items():
        if key not in convention:
            raise ModelError(f"model {name} does not record {key!r} in its input convention "
                             f"(this run needs {key}={want!r})")
        if not _same(convention[key], want):
            raise ModelError(f"model {name} was trained with {key}={convention[key]!r} but "
                             f"this run uses {key}={want!r}")

    model.to(target).eval()
    identity = {"file": name, "sha256": digest}
    logger.info("loaded checkpoint %s (sha256 %s, base width %d) on %s", path, digest[:12],
                model.base_width, target)
    return LoadedModel(model=model, architecture=dict(architecture),
                       input_convention=dict(convention), training=dict(training),
                       identity=identity)
