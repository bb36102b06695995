# Thermal convection in a box heated from below (Blankenbach et al. 1989), non-dimensional:
# unit depth, kappa = 1, viscosity 1 at T = 0, buoyancy Ra T e_z, time in diffusion units.
# Run with scheme=stokes (experiments blankenbach_1a, 1b, 1c, 2a).
name: convection     # scene builder name (fixed for this file)
dim: 2               # 2 only
dx: 0.03125          # particle spacing (1/32); must divide the depth and the width
aspect: 1.0          # box width / depth
Ra: 1.0e+4           # Rayleigh number (of the viscosity at T = 0)
gamma: 0.0           # eta = exp(-gamma T); case 2a: ln(1000) = 6.907755
amplitude: 0.01      # initial perturbation: T = (1 - z) + amplitude cos(pi x / aspect) sin(pi z)
T_bottom: 1.0        # bottom temperature
T_top: 0.0           # top temperature
t_end: 0.5           # end time (diffusion units)
