# @package _global_
# The first run (`make run`): the 2D dam break through the wall impact in about a minute.
# The Lobovsky tank (H = 0.3 m) at dx = 0.02 m (888 particles) to t = 0.7 s: the collapse, the
# surge along the floor, the impact at the right wall (t ~ 0.43 s) and the run-up to the top of
# the wall (~0.6 s), in 4,110 explicit steps; within 2 minutes on a 2-core machine, install
# included (measured: docs/pictures.md). `torchsph` without it runs the full default case
# (dx = 0.01 m, 2,661 particles, to t = 1 s).
defaults:
  - override /scene: dam_break
scene:
  dx: 0.02           # particle spacing [m] (the scene's default: 0.01)
  t_end: 0.7         # end time [s]: impact and run-up included (t* = 4.0)
output:
  every: 0.02        # a frame every 20 ms (36 frames)
  probe_every: 1.0e-3  # sensors and gauges every 1 ms (the scene's default: 0.5 ms)
