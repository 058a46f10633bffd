"""What the Model field says about a U-Net checkpoint, read without torch.

A checkpoint (:func:`core.network.save_checkpoint`) is a zip file whose
``data.pkl`` holds plain dicts beside the tensors' pickled stubs. The
architecture and the file's SHA-256 are all the field needs, so this module
unpickles that one member with a loader that turns every tensor into
``None`` and refuses any other class: importing torch would cost the window
seconds at start-up. The engine still checks the checkpoint fully when a
run loads it.
"""

from __future__ import annotations

import hashlib
import io
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path

from core.errors import ModelError

#: Hex digits of the short hash shown (as the engine's log lines).
SHORT_HASH = 12
#: The only classes a checkpoint's pickle names: tensor and storage rebuilders become stubs.
_STUB_CLASSES = {("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_parameter"),
                 ("torch", "FloatStorage"), ("torch", "DoubleStorage"), ("torch", "HalfStorage"),
                 ("torch", "BFloat16Storage"), ("torch", "LongStorage"), ("torch", "IntStorage"),
                 ("torch", "BoolStorage"), ("torch", "ByteStorage")}


def _stub(*_args, **_kwargs) -> None:
    return None


class _HeaderUnpickler(pickle.Unpickler):
    """Reads a checkpoint's dicts; tensors come out as ``None``, other classes are refused."""

    def find_class(self, module: str, name: str):
        if (module, name) in _STUB_CLASSES:
            return _stub
        if (module, name) == ("collections", "OrderedDict"):
            return dict
        raise pickle.UnpicklingError(f"{module}.{name}")

    def persistent_load(self, pid) -> None:
        return None


@dataclass(frozen=True)
class ModelInfo:
    """The checkpoint a U-Net run will use.

    Attributes
    ----------
    path : Path
    shipped : bool
        Whether it is the default model that comes with the program.
    base_width : int
        Filters of the network's first level.
    sha256 : str
        Hex digest of the file's bytes (the run record's ``model.sha256``).
    card : Path or None
        The model card beside a shipped model.
    """

    path: Path
    shipped: bool
    base_width: int
    sha256: str
    card: Path | None = None

    @property
    def short_hash(self) -> str:
        """The first :data:`SHORT_HASH` hex digits of the digest."""
        return self.sha256[:SHORT_HASH]

    def summary(self) -> str:
        """One line: which model, its base width and short hash."""
        name = "shipped default" if self.shipped else self.path.name
        return f"{name}, base width {self.base_width}, sha256 {self.short_hash}"


def read_model_info(path: str | Path, shipped: bool = False,
                    card: Path | None = None) -> ModelInfo:
    """Base width and SHA-256 of the checkpoint ``path``, without loading the network.

    Raises
    ------
    ModelError
        If the file is missing or unreadable, or not a U-Net checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: the model file does not exist")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ModelError(f"{path}: the model file cannot be read ({exc.strerror})") from None
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            pickled = next(n for n in archive.namelist() if n.endswith("/data.pkl"))
            payload = _HeaderUnpickler(io.BytesIO(archive.read(pickled))).load()
    except (zipfile.BadZipFile, StopIteration, pickle.UnpicklingError, EOFError, ValueError,
            TypeError, AttributeError, IndexError, KeyError) as exc:
        raise ModelError(f"{path.name} is not a U-Net checkpoint written by subsidence") \
            from exc
    architecture = payload.get("architecture") if isinstance(payload, dict) else None
    width = architecture.get("base_width") if isinstance(architecture, dict) else None
    if not isinstance(width, int) or isinstance(width, bool):
        raise ModelError(f"{path.name} is not a U-Net checkpoint written by subsidence")
    return ModelInfo(path, shipped, width, hashlib.sha256(data).hexdigest(),
                     card if card is not None and card.is_file() else None)
