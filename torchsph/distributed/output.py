"""Rank-aware run output: every rank calls the writer, rank 0 writes one file.

:class:`GatheringWriter` stands in for a :class:`~torchsph.io.writer.RunWriter` on every rank
(the run loop calls it at the same steps on all ranks): frames are gathered to rank 0, sorted by
global particle id and written there in the serial layout; series rows come from globally
reduced diagnostics and are written by rank 0 only.
"""

from __future__ import annotations

import torch.distributed as dist

from ..io.xdmf import write_xdmf_ranks
from .comm import broadcast_object


class GatheringWriter:
    """Args: domain: the run's :class:`~torchsph.distributed.domain.Domain`; writer: the real
    writer on rank 0 (``None`` on the other ranks); derived_fields: as
    :class:`~torchsph.io.writer.RunWriter`'s (the same on every rank)."""

    def __init__(self, domain, writer=None, *, derived_fields: tuple[str, ...] = ()):
        self.domain = domain
        self.writer = writer
        self._times = list(broadcast_object(list(writer.times) if writer is not None else None))
        self.derived_fields = tuple(derived_fields)

    @property
    def n_frames(self) -> int:
        return len(self._times)

    @property
    def times(self) -> list[float]:
        return list(self._times)

    def write_frame(self, state, extra_fields=None):
        if extra_fields:
            full, fields = self.domain.gather(state, extra_fields=extra_fields)
        else:
            full, fields = self.domain.gather(state), None
        t = float(state.t)
        self._times = [s for s in self._times if s < t] + [t]
        if self.writer is not None:
            return self.writer.write_frame(full, extra_fields=fields)
        return len(self._times) - 1

    def write_series(self, group: str, row: dict) -> None:
        if self.writer is not None:
            self.writer.write_series(group, row)

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def close(self, consolidate: bool = True, **kw):
        path = self.writer.close(consolidate, **kw) if self.writer is not None else None
        return broadcast_object(path)


class GatheredProbes:
    """Probes sampled on the gathered state (rank 0), so that kernel interpolations see every
    particle near a probe point, whichever rank owns it. Costs one gather per sample."""

    def __init__(self, domain, probes):
        self.domain = domain
        self.probes = probes

    def __getattr__(self, name):
        return getattr(self.probes, name)

    def sample(self, state) -> dict:
        full = self.domain.gather(state)
        if full is None:  # not rank 0: the GatheringWriter drops the row anyway
            return {"t": state.t}
        return self.probes.sample(full)


class RankFilesWriter:
    """Per-rank run files (``output.per_rank``): rank r writes its owned particles to its own
    :class:`~torchsph.io.writer.RunWriter` (``<stem>.rank<r>.h5``: no gather, no traffic),
    series rows go to rank 0's file, and at close rank 0 writes ``<stem>.xdmf``, a temporal
    collection of spatial collections that opens the ranks' files as one point cloud
    (ParaView, VisIt). Sorting by the global id ``id`` recovers the serial layout.

    Args: domain: the run's Domain; writer: this rank's RunWriter; xdmf: the assembling
    XDMF path (rank 0 writes it). The derived fields are the rank writer's.
    """

    def __init__(self, domain, writer, xdmf):
        self.domain, self.writer, self.xdmf = domain, writer, xdmf

    @property
    def derived_fields(self) -> tuple[str, ...]:
        return self.writer.derived_fields

    @property
    def n_frames(self) -> int:
        return self.writer.n_frames

    @property
    def times(self) -> list[float]:
        return self.writer.times

    def write_frame(self, state, extra_fields=None):
        return self.writer.write_frame(state, extra_fields=extra_fields)

    def write_series(self, group: str, row: dict) -> None:
        if self.domain.rank == 0:
            self.writer.write_series(group, row)

    def flush(self) -> None:
        self.writer.flush()

    def close(self, consolidate: bool = True, **kw):
        mine = self.writer.close(consolidate, xdmf=False)
        paths = [None] * self.domain.world
        dist.all_gather_object(paths, str(mine), group=self.domain.group)
        if self.domain.rank == 0:
            write_xdmf_ranks(paths, self.xdmf)
        dist.barrier(group=self.domain.group)
        return self.xdmf
