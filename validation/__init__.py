"""Independent validation world: synthetic two-epoch UAV-photogrammetry farmland scenes.

Written from the method paper and general knowledge of farmland and dense image
matching, without the project's training generator, so that models can be judged
on a world they were not trained on. See ``README.md``.
"""

from .crops import COVERS
from .scenarios import SCENARIOS

__all__ = ["COVERS", "SCENARIOS", "World", "build", "write"]


def __getattr__(name):
    # Imported lazily so that ``python -m validation.world`` runs the module only once.
    if name in ("World", "build", "write"):
        from . import world
        return getattr(world, name)
    raise AttributeError(f"module 'validation' has no attribute {name!r}")
