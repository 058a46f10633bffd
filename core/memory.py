"""Memory of a run: the budget it plans with, and the process's own use.

:func:`check_memory` refuses, before any point is read, a raster that would
not fit; :func:`available_memory` is what it compares with. The allocator
helpers keep a long tiled run's resident memory at its tiles' size, and
:func:`peak_rss` measures it for the run record.
"""

from __future__ import annotations

import os
import resource

from core.config import PipelineConfig
from core.errors import ParameterError
from core.grid import GridSpec

#: Peak resident bytes per window cell of one tile: both epochs' raw ``uni``
#: plus the outlier removal, inpainting and smoothing workspace of one epoch at
#: a time (measured: about 110 B traced by tracemalloc, 196 B of resident
#: memory per raster cell for a whole untiled run, allocator slack included).
BYTES_PER_CELL = 200
#: Extra bytes per window cell in dense mode: both epochs' cleaned ``uni``,
#: observed mask, dense correction and ``ln σ²``.
DENSE_BYTES_PER_CELL = 40
#: An automatic run stays untiled while its raster needs at most this much.
UNTILED_BUDGET = 4 * 2**30
#: Peak bytes held per ``uni`` cell, by method: the U-Net path keeps, per tile,
#: both raw ``uni`` rasters plus one epoch's cleaning workspace (see
#: :data:`BYTES_PER_CELL`); the baseline and the filters ``uni``,
#: counts and the square owners (the filters' own grids are coarser and their
#: points are accounted for by the filters themselves).
_BYTES_PER_CELL = {"unet": BYTES_PER_CELL, "none": 24, "smrf": 24, "csf": 24, "atin": 24}
#: Share of the available memory a run may plan to use.
MEMORY_SHARE = 0.8


def available_memory() -> int:
    """Bytes of memory available to new allocations (``MemAvailable`` on Linux)."""
    have = proc_bytes("/proc/meminfo", "MemAvailable")
    return have if have is not None else \
        os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def check_memory(grid: GridSpec, config: PipelineConfig, copies: int = 1,
                 dense: bool = False) -> None:
    """Refuse, before reading, a raster (``copies`` of it at once) that would not fit."""
    per_cell = _BYTES_PER_CELL[config.method] + (DENSE_BYTES_PER_CELL if dense else 0)
    need = copies * grid.nrows * grid.ncols * per_cell
    have = available_memory()
    if need > MEMORY_SHARE * have:
        if copies == 1:
            what, hint = f"the region needs a {grid.nrows} x {grid.ncols} cell raster", \
                "process a smaller region"
        else:
            what, hint = (f"{copies} parallel tiles need {grid.nrows} x {grid.ncols} cells each",
                          "pass a smaller --tile-size or fewer --workers")
        raise ParameterError(
            f"{what} (about {need / 2**30:.1f} GiB), more than the {have / 2**30:.1f} GiB of "
            f"memory available; {hint}")


def _libc():
    """glibc through ctypes, or ``None`` elsewhere (then the allocator is left alone)."""
    global _LIBC
    if _LIBC is None:
        import ctypes
        import ctypes.util

        try:
            _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
            _LIBC.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        except (OSError, AttributeError):
            _LIBC = False
    return _LIBC or None


_LIBC = None
#: glibc's ``M_MMAP_THRESHOLD`` parameter number.
_M_MMAP_THRESHOLD = -3


def bound_allocator() -> None:
    """Keep freed tile rasters from piling up in the heap (glibc; once per process).

    glibc serves blocks below an adaptive threshold (up to 32 MB) from its
    heap and keeps them after they are freed; with rasters of varying sizes
    tile after tile the heap fragments and resident memory creeps up (to 3x
    the traced peak here). A fixed 1 MiB threshold maps every raster-sized
    block on its own, so it goes back to the system when freed.
    """
    global _BOUNDED
    libc = _libc()
    if libc is not None and not _BOUNDED:
        libc.mallopt(_M_MMAP_THRESHOLD, 1 << 20)
        _BOUNDED = True


_BOUNDED = False


def release_freed_memory() -> None:
    """Return the heap's free pages to the system after a tile (glibc)."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)


def peak_rss() -> int:
    """High-water resident memory of this process's own address space, bytes.

    Linux's ``VmHWM``: ``getrusage``'s ``ru_maxrss`` also keeps the high-water
    mark of the process that forked this one (a GUI, a benchmark that has
    just written a survey), which says nothing about the run.
    """
    hwm = proc_bytes("/proc/self/status", "VmHWM")
    return hwm if hwm is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def proc_bytes(path: str, key: str) -> int | None:
    """The ``key: N kB`` field of a Linux ``/proc`` file in bytes; ``None`` if unreadable."""
    try:
        with open(path, encoding="ascii") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None
