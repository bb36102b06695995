# @package _global_
# Blankenbach et al. (1989) case 1b: Ra = 1e5, constant viscosity, steady Nu = 10.534095,
# Vrms = 193.21454. torchsph experiment=blankenbach_1b
defaults:
  - override /scene: convection
  - override /scheme: stokes
  - override /solver: mg_fgmres
scene:
  Ra: 1.0e+5
  dx: 0.015625       # 64 x 64 particles
  t_end: 0.3
scheme:
  stop_at_steady: true
output:
  every: 0.002
