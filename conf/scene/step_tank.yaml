# Water at rest over a step at the right wall: particles near the step see the floor, the riser
# and the upper floor in one support. p = rho g (H - z), v = 0.
name: step_tank      # scene builder name (fixed for this file)
dim: 2               # 2 only
dx: 0.02             # particle spacing [m]
H: 0.3               # water depth above the lower floor [m]
W: 0.3               # tank width [m]
step_height: 0.1     # height of the step [m]
step_width: 0.1      # width of the step (against the right wall) [m]
rho0: 1000.0         # density [kg/m^3]
nu: 0.0              # kinematic viscosity [m^2/s]
g: 9.81              # gravity [m/s^2]
t_end: 1.0           # end time [s]
