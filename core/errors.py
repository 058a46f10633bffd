"""The engine's single error tree.

Every error the engine raises on purpose derives from :class:`SubsidenceError`
and also from the built-in that fits it, so callers can catch either. Each
message names the offending value and what was expected; front ends show the
message as it is (a dialog in the GUI, one line on stderr in the CLI).
"""


class SubsidenceError(Exception):
    """Root of every error raised on purpose by the engine."""


class ParameterError(SubsidenceError, ValueError):
    """A parameter value is outside its valid range."""


class InputFileError(SubsidenceError, OSError):
    """An input file cannot be opened or read."""


class MissingFileError(InputFileError, FileNotFoundError):
    """An input file does not exist."""


class InputContentError(SubsidenceError, ValueError):
    """An input file was read, but what it holds is malformed (CSV, record, saved session)."""


class PointCloudFormatError(SubsidenceError, ValueError):
    """A file is not a readable LAS/LAZ cloud (bad header, truncation, codec failure)."""


class EmptyDataError(SubsidenceError, ValueError):
    """The inputs hold no usable points: zero points, no overlap, region outside data."""


class CRSError(SubsidenceError, ValueError):
    """Coordinate reference systems are missing, unusable or in conflict."""


class RegionError(SubsidenceError, ValueError):
    """The region polygon is missing, empty or unreadable."""


class ModelError(SubsidenceError, ValueError):
    """A network checkpoint is missing, unreadable or does not match the architecture."""


class OutputError(SubsidenceError, OSError):
    """Output cannot be written, or would overwrite existing files."""


class EngineError(SubsidenceError, RuntimeError):
    """A processing step failed while running (a worker process crashed or was killed)."""


class CancelledError(SubsidenceError):
    """The caller's cancel check asked the running job to stop."""
