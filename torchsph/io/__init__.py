"""Output: crash-safe HDF5 run files, an XDMF sidecar for ParaView, atomic checkpoints.

- ``RunWriter`` writes frames, metadata and series to ``<stem>.h5`` (see ``writer`` for the
  stable layout and the crash-safety design); ``RunFile`` reads them back.
- ``write_xdmf`` writes ``<stem>.xdmf`` beside a run file.
- ``save_checkpoint`` / ``load_checkpoint`` store restart data atomically.
"""

from .checkpoint import (
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
    state_from_dict,
    state_to_dict,
)
from .reader import RunFile, RunFileError, RunFileNotFoundError, run_paths
from .writer import DEFAULT_FIELDS, RunWriter
from .xdmf import write_xdmf

__all__ = [
    "DEFAULT_FIELDS",
    "CheckpointError",
    "RunFile",
    "RunFileError",
    "RunFileNotFoundError",
    "RunWriter",
    "load_checkpoint",
    "run_paths",
    "save_checkpoint",
    "state_from_dict",
    "state_to_dict",
    "write_xdmf",
]
