# Where and in what precision to compute.
device: cpu          # cpu | cuda | cuda:N
dtype: float64       # float32 | float64
threads: 0           # CPU threads for torch (0 = torch default)
seed: 0              # torch random seed
