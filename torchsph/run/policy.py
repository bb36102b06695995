"""The run policy: what the run loop does when a step fails and which particles it may remove.

A :class:`RunPolicy` is a frozen value passed to :class:`~torchsph.run.simulation.Simulation`;
:meth:`RunPolicy.from_config` reads it from the validated ``runtime``, ``neighbours`` and
``output`` groups.
"""

from __future__ import annotations

from dataclasses import dataclass

ON_FAILURE = ("stop", "retry")
OUT_OF_DOMAIN = ("error", "remove")


@dataclass(frozen=True)
class RunPolicy:
    """Failure and removal policy of a run.

    Attributes:
        on_failure: ``"stop"`` raises on a failed step; ``"retry"`` repeats it from the same
            state with dt x ``retry_factor``, up to ``max_retries`` times.
        max_retries: retries of one step. retry_factor: dt factor per retry, in (0, 1).
        out_of_domain: fluid particles that left the domain stop the run (``"error"``) or
            are removed (``"remove"``; DualSPHysics' excluded particles), counted in
            ``n_lost``, up to a fraction ``max_lost`` of the fluid.
        max_lost: the largest fraction of the fluid particles a run may remove (out of
            domain and spray together).
        spray_speed: [m/s] isolated fluid particles faster than this are removed (counted in
            ``n_lost`` and ``n_spray``); 0 = off. "Isolated": fewer neighbour pairs than
            ``spray_neighbours`` x the bulk's median count.
        spray_neighbours: the isolation threshold, a fraction of the bulk's median pairs.
        probe_every: [s] interval of the probe samples (0 = every step).
        max_speed: [m/s] the blow-up guard: the run stops when a fluid particle is faster
            (checked with the state, every ``check_every`` steps); 0 = off.
        min_dt_fraction: the run stops when the stable dt falls below this fraction of the
            run's first one (a collapsing step: the run diverges); 0 = off.
    """

    on_failure: str = "stop"
    max_retries: int = 3
    retry_factor: float = 0.5
    out_of_domain: str = "error"
    max_lost: float = 0.0
    spray_speed: float = 0.0
    spray_neighbours: float = 0.15
    probe_every: float = 0.0
    max_speed: float = 0.0
    min_dt_fraction: float = 0.0

    def __post_init__(self):
        if self.on_failure not in ON_FAILURE:
            raise ValueError(f"on_failure = {self.on_failure!r}: allowed {ON_FAILURE}")
        if self.out_of_domain not in OUT_OF_DOMAIN:
            raise ValueError(f"out_of_domain = {self.out_of_domain!r}: allowed {OUT_OF_DOMAIN}")

    @property
    def retry(self) -> bool:
        return self.on_failure == "retry"

    @property
    def remove_out_of_domain(self) -> bool:
        return self.out_of_domain == "remove"

    @classmethod
    def from_config(cls, c: dict, *, spray: float, u_ref: float) -> RunPolicy:
        """From a validated config ``c``; ``neighbours.spray_speed`` is in units of the
        scene's reference speed ``u_ref`` [m/s], null = the scene's ``spray`` default; so is
        ``runtime.max_speed_factor``."""
        nb, rt = c["neighbours"], c["runtime"]
        factor = spray if nb["spray_speed"] is None else nb["spray_speed"]
        return cls(
            on_failure=rt["on_failure"],
            max_retries=rt["max_retries"],
            retry_factor=rt["retry_factor"],
            out_of_domain=nb["out_of_domain"],
            max_lost=nb["max_lost"],
            spray_speed=factor * u_ref,
            spray_neighbours=nb["spray_neighbours"],
            probe_every=c["output"]["probe_every"],
            max_speed=rt["max_speed_factor"] * u_ref,
            min_dt_fraction=rt["min_dt_fraction"],
        )
