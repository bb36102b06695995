# @package _global_
# The report's Lobovsky et al. (2014) dam break: spacing 0.0025 m, dt 1e-4 s,
# rho 1000 kg/m^3, nu 1e-6 m^2/s, to t* = 8 (1.40 s). The implicit schemes take the report's
# fixed step on the command line (scheme.dt=1e-4); the explicit one keeps its acoustic step.
defaults:
  - override /scene: dam_break
scene:
  dx: 0.0025         # the report's particle diameter [m]
  rho0: 1000.0       # [kg/m^3]
  nu: 1.0e-6         # [m^2/s]
  t_end: 1.4         # t* = 8
neighbours:
  skin: 0.3          # list skin [fraction of the support]: fewer rebuilds at the implicit
                     # schemes' dt = 1e-4 s (the explicit runs measured used 0.15)
  max_lost: 0.10     # spray and out-of-domain removal allowed up to 10 % of the fluid (the
                     # 2D single-phase splash after t* ~ 7 takes 6.3 % in ISPH at this dx)
output:
  every: 0.05        # frames every 50 ms (32,190 particles: 29 frames)
  checkpoint_every: 0.1  # a restartable checkpoint every 0.1 s of simulated time
  probe_every: 1.0e-4    # sensors and gauges every 1e-4 s (every step at scheme.dt = 1e-4)
