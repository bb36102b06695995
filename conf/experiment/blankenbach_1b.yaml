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
  upwind: 1.0         # gradient-corrected upwind dissipation: 32^2 Nu +0.35 % (central +12.6 %)
  cfl: 0.3            # AB2 central advection: Ra 1e5 at 16^2 blew up at cfl 0.6 (cell Peclet ~ 25)
output:
  fields: [x, v, p, rho, kind, id, T]   # the temperature in every frame (ParaView: T)
  every: 0.002
