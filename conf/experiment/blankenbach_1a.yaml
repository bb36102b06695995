# @package _global_
# Blankenbach et al. (1989) case 1a: Ra = 1e4, constant viscosity, steady Nu = 4.884409,
# Vrms = 42.864947. torchsph experiment=blankenbach_1a
defaults:
  - override /scene: convection
  - override /scheme: stokes
  - override /solver: mg_fgmres
scene:
  Ra: 1.0e+4
  dx: 0.015625       # 64 x 64 particles
  t_end: 0.5
scheme:
  stop_at_steady: true
output:
  fields: [x, v, p, rho, kind, id, T]   # the temperature in every frame (ParaView: T)
  every: 0.005
