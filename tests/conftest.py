"""Shared fixtures: small synthetic epochs and tiny networks with known outputs."""

from pathlib import Path

import numpy as np
import pytest

from core.synthetic import SceneSpec, epoch_points, write_las

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

#: Bare ground, no holes, 20 m region: every node is determinable.
BARE = SceneSpec(seed=11, size=20.0, margin=11.0, density=700.0, vegetation=0.0,
                 hole_fraction=0.0, basin_depth=0.0, trees_per_ha=0.0, hedges=False)


def shared(relative: str) -> Path:
    """A file of the shared real-data collection; skips the test when it is absent."""
    path = SHARED_DATA / relative
    if not path.exists():
        pytest.skip(f"shared data not available: {path}")
    return path


@pytest.fixture(scope="session")
def bare_pair(tmp_path_factory):
    """Bare-ground epochs of a 20 m square: epoch 2 is epoch 1 lowered by exactly 0.30 m.

    Returns a dict with ``epoch1``, ``epoch2`` (LAS 1.4, EPSG:2180) and ``region`` (WKT).
    """
    folder = tmp_path_factory.mktemp("bare")
    x, y, z = epoch_points(BARE, 1)
    write_las(folder / "e1.las", x, y, z, BARE.crs)
    write_las(folder / "e2.las", x, y, z - 0.30, BARE.crs)
    return {"epoch1": folder / "e1.las", "epoch2": folder / "e2.las", "region": BARE.region_wkt}


def constant_checkpoint(path: Path, correction: float = 0.0, u: float = 0.1,
                        base_width: int = 4) -> Path:
    """Save a U-Net whose every output cell is ``(correction, ln u²)``."""
    import torch

    from core.network import UNet, save_checkpoint

    model = UNet(base_width=base_width)
    with torch.no_grad():
        model.final.weight.zero_()
        model.final.bias.copy_(torch.tensor([correction, float(np.log(u * u))]))
    save_checkpoint(path, model, training={"note": "constant test model"})
    return path


def random_checkpoint(path: Path, base_width: int = 4, seed: int = 0) -> Path:
    """Save a randomly initialised U-Net (fixed seed)."""
    import torch

    from core.network import UNet, save_checkpoint

    torch.manual_seed(seed)
    save_checkpoint(path, UNet(base_width=base_width), training={"note": "random test model"})
    return path


@pytest.fixture(scope="session")
def zero_model(tmp_path_factory):
    """A checkpoint predicting zero correction with u = 0.1 m everywhere."""
    return constant_checkpoint(tmp_path_factory.mktemp("models") / "zero.pt")


@pytest.fixture(scope="session")
def random_model(tmp_path_factory):
    """A checkpoint of a random base-4 U-Net."""
    return random_checkpoint(tmp_path_factory.mktemp("models") / "random.pt")
