# GPU run in single precision.
device: cuda         # cpu | cuda | cuda:N
dtype: float32       # float32 | float64
threads: 0           # CPU threads for torch (0 = torch default)
seed: 0              # torch random seed
