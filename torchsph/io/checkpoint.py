"""Atomic checkpoints that restart bit-for-bit.

A checkpoint is a dict serialised with ``torch.save`` in memory, written to ``<path>.tmp``,
fsync'ed and ``os.replace``'d over ``path``, so a crash leaves either the previous checkpoint or
the new one; a full disk raises ``DiskFullError`` (bytes needed and free) and leaves no ``.tmp``. It holds only
tensors and plain Python values (dict, list, tuple, set, str, bytes, int, float, complex, bool,
None, torch.dtype/device/Size) so it loads with ``torch.load(weights_only=True)``.

Required keys: ``state`` (``state_to_dict`` output; a ``ParticleState`` is converted on save),
``step`` (int) and ``version`` (checkpoint format, filled in on save). Typical others: ``config``
(YAML text), ``scheme`` / ``neighbours`` (carried tensors), ``torchsph_version``.
"""

from __future__ import annotations

import collections
import io
import os
import pathlib

import torch

from torchsph.state import ParticleState

from .files import torchsph_version, write_bytes_atomic

__all__ = [
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "checkpoint_time",
    "load_checkpoint",
    "save_checkpoint",
    "state_from_dict",
    "state_to_dict",
]

CHECKPOINT_VERSION = 1
REQUIRED_KEYS = ("state", "step", "version")
_STATE_TENSORS = ("x", "v", "p", "rho", "m", "kind", "id")
_PLAIN = (str, bytes, int, float, complex, bool, type(None), torch.dtype, torch.device)


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, unreadable (truncated/corrupt) or incomplete."""


def state_to_dict(state: ParticleState) -> dict:
    """``ParticleState`` -> dict of (detached) tensors, ``t`` (float) and ``extra`` (dict)."""
    out: dict = {k: getattr(state, k).detach() for k in _STATE_TENSORS}
    out["t"] = float(state.t)
    out["extra"] = {k: v.detach() for k, v in state.extra.items()}
    return out


def state_from_dict(d: dict, device=None) -> ParticleState:
    """Inverse of ``state_to_dict``; tensors are moved to ``device`` if given (dtypes kept)."""
    missing = [k for k in (*_STATE_TENSORS, "t") if k not in d]
    if missing:
        raise KeyError(f"state dict lacks {missing}")

    def mv(t: torch.Tensor) -> torch.Tensor:
        return t if device is None else t.to(device)

    return ParticleState(
        **{k: mv(d[k]) for k in _STATE_TENSORS},
        t=float(d["t"]),
        extra={k: mv(v) for k, v in dict(d.get("extra", {})).items()},
    )


def _check_plain(obj, where: str) -> None:
    """Raise TypeError for objects ``torch.load(weights_only=True)`` would refuse."""
    if isinstance(obj, (torch.Tensor, torch.Size)) or type(obj) in _PLAIN:
        return  # exact types: subclasses (e.g. torch's TorchVersion str) do not load
    if isinstance(obj, (dict, collections.OrderedDict)):
        for k, v in obj.items():
            if type(k) not in _PLAIN:
                raise TypeError(f"checkpoint key {where}[{k!r}] has type {type(k).__name__}")
            _check_plain(v, f"{where}[{k!r}]")
        return
    if isinstance(obj, (list, tuple, set, frozenset)):
        for i, v in enumerate(obj):
            _check_plain(v, f"{where}[{i}]")
        return
    raise TypeError(
        f"checkpoint value {where} has type {type(obj).__name__}; only tensors and plain Python "
        f"values are allowed (convert numpy arrays with torch.from_numpy)"
    )


def save_checkpoint(path: os.PathLike | str, payload: dict, *, fsync: bool = True) -> pathlib.Path:
    """Save ``payload`` atomically to ``path`` (tmp + fsync + ``os.replace``); returns the path.

    ``payload['state']`` may be a ``ParticleState``; ``version``, ``torchsph_version`` and
    ``torch_version`` are filled in when absent. Raises ValueError when ``state`` or ``step`` is
    missing and TypeError for values that would not load with ``weights_only=True``.
    """
    path = pathlib.Path(path)
    payload = dict(payload)
    if isinstance(payload.get("state"), ParticleState):
        payload["state"] = state_to_dict(payload["state"])
    missing = [k for k in ("state", "step") if k not in payload]
    if missing:
        raise ValueError(f"checkpoint payload lacks required keys {missing}")
    payload.setdefault("version", CHECKPOINT_VERSION)
    payload.setdefault("torchsph_version", torchsph_version())
    payload.setdefault("torch_version", str(torch.__version__))
    _check_plain(payload, "payload")
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()  # serialised first: a full disk is then one clean error with the size
    torch.save(payload, buf)
    # full disk (DiskFullError), a signal: no partial file left, the old one intact
    return write_bytes_atomic(path, buf.getbuffer(), fsync=fsync)


def load_checkpoint(path: os.PathLike | str, *, map_location=None) -> dict:
    """Load a checkpoint written by ``save_checkpoint`` (``torch.load(weights_only=True)``).

    Raises ``CheckpointError`` naming the path and reason when the file is missing, truncated or
    corrupt, not a dict, lacks ``state``/``step``/``version`` or has a newer format version.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        what = "is not a file" if path.exists() else "does not exist"
        raise CheckpointError(f"checkpoint {path} {what}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:
        raise CheckpointError(
            f"checkpoint {path} cannot be read (truncated or corrupt?): {type(err).__name__}: {err}"
        ) from err
    if not isinstance(payload, dict):
        raise CheckpointError(f"checkpoint {path} holds a {type(payload).__name__}, not a dict")
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks required keys {missing}")
    version = payload["version"]
    if not isinstance(version, int) or version > CHECKPOINT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format version {version!r}; this torchsph reads "
            f"<= {CHECKPOINT_VERSION}"
        )
    state = payload["state"]
    if not isinstance(state, dict) or any(k not in state for k in (*_STATE_TENSORS, "t")):
        have = sorted(state) if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(
            f"checkpoint {path}: 'state' must hold {[*_STATE_TENSORS, 't']}, has {have}"
        )
    return payload


def checkpoint_time(path: os.PathLike | str) -> float | None:
    """The time [s] of the checkpoint at ``path`` (tensors memory-mapped, not read); None when
    there is no readable checkpoint there."""
    path = pathlib.Path(path)
    if not path.is_file():
        return None
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        return float(payload["state"]["t"])
    except Exception:  # noqa: BLE001 - any unreadable file: no time
        return None
