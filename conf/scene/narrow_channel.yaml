# Poiseuille flow in a channel only n_across particle spacings wide: both walls inside every
# fluid particle's kernel support (the case projection ISPH gets wrong). Periodic in x.
name: narrow_channel # scene builder name (fixed for this file)
dim: 2               # 2 only
dx: 2.5e-4           # particle spacing [m]; the gap is n_across * dx
n_across: 3          # fluid particles across the gap (>= 2)
F: 2.0e-4            # body force per unit mass along x [m/s^2]
nu: 1.0e-6           # kinematic viscosity [m^2/s]
rho0: 1000.0         # density [kg/m^3]
t_end: 1.0           # end time [s] (steady after ~ gap^2 / nu)
