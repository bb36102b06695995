# GPU run in single precision: the CPU settings (runtime/cpu.yaml) on a CUDA device.
defaults:
  - cpu
  - _self_

device: cuda         # cpu | cuda | cuda:N
dtype: float32       # float32 | float64
