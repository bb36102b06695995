# Water at rest in a tank: p = rho g (H - z), v = 0.
name: hydrostatic    # scene builder name (fixed for this file)
dim: 2               # 2 or 3
dx: 0.02             # particle spacing [m]
H: 0.3               # water depth [m]
W: 0.3               # tank width [m] (W x W in 3D)
rho0: 1000.0         # reference density [kg/m^3]
nu: 0.0              # kinematic viscosity [m^2/s]
g: 9.81              # gravity [m/s^2]
t_end: 1.0           # end time [s]
disorder: 0.0        # initial random displacement, fraction of dx
seed: 0              # random seed for the disorder
