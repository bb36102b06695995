# Where and in what precision to compute.
device: cpu          # cpu | cuda | cuda:N
dtype: float64       # float32 | float64
threads: 0           # CPU threads for torch (0 = auto: 1 below 2e4 particles, else torch default)
seed: 0              # torch random seed
on_failure: stop     # stop | retry: a failed step (solver divergence, NaN) is retried with a smaller dt
max_retries: 3       # retries of one step before the run stops
retry_factor: 0.5    # dt multiplier per retry
