"""Rank-aware run output: every rank calls the writer, rank 0 writes one file.

:class:`GatheringWriter` stands in for a :class:`~torchsph.io.writer.RunWriter` on every rank
(the run loop calls it at the same steps on all ranks): frames are gathered to rank 0, sorted by
global particle id and written there in the serial layout; series rows come from globally
reduced diagnostics and are written by rank 0 only.
"""

from __future__ import annotations

from .comm import broadcast_object


class GatheringWriter:
    """Args: domain: the run's :class:`~torchsph.distributed.domain.Domain`; writer: the real
    writer on rank 0 (``None`` on the other ranks)."""

    def __init__(self, domain, writer=None):
        self.domain = domain
        self.writer = writer
        self._times = list(broadcast_object(list(writer.times) if writer is not None else None))
        self.requested_extra = ()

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
