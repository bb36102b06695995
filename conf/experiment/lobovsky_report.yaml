# @package _global_
# The report's Lobovsky et al. (2014) dam break: spacing 0.0025 m, dt 1e-4 s,
# rho 1000 kg/m^3, nu 1e-6 m^2/s, to t* = 8 (1.40 s).
defaults:
  - override /scene: dam_break
scene:
  dx: 0.0025         # the report's particle diameter [m]
  rho0: 1000.0       # [kg/m^3]
  nu: 1.0e-6         # [m^2/s]
  t_end: 1.4         # t* = 8
output:
  every: 0.005       # frames every 5 ms
