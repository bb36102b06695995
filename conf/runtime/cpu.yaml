# Where and in what precision to compute.
device: cpu          # cpu | cuda | cuda:N
dtype: float64       # float32 | float64
threads: 0           # CPU threads for torch (0 = auto: 1 below 2e4 particles, else torch default)
seed: 0              # torch random seed
on_failure: stop     # stop | retry: a failed step (solver divergence, NaN) is retried with a smaller dt
max_retries: 3       # retries of one step before the run stops
retry_factor: 0.5    # dt multiplier per retry
# blow-up guard, checked with the state (every 20 steps and at each frame): the run stops
# (exit 3, the last good state saved to checkpoint.failed.pt) when
max_speed_factor: 100    # a fluid particle is faster than this x the scene's u_ref (0 = off)
min_dt_fraction: 1.0e-3  # the stable dt falls below this fraction of the run's first (0 = off)
