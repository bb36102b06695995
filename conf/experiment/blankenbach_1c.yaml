# @package _global_
# Blankenbach et al. (1989) case 1c: Ra = 1e6, constant viscosity, steady Nu = 21.972465,
# Vrms = 833.98977. torchsph experiment=blankenbach_1c
defaults:
  - override /scene: convection
  - override /scheme: stokes
  - override /solver: mg_fgmres
scene:
  Ra: 1.0e+6
  dx: 0.0078125      # 128 x 128 particles
  t_end: 0.1
scheme:
  stop_at_steady: true
output:
  every: 0.0005
