# Viscous gravity current (Huppert 1982): a block 2L wide and H high of very viscous fluid,
# centred on x = 0, spreads on a no-slip floor; half-current front x_N = 1.411 (g A^3 t/(3 nu))^(1/5), A = L H.
name: viscous_gravity_current  # scene builder name (fixed for this file)
dim: 2               # 2 only
dx: 0.05             # particle spacing [m]
L: 1.0               # half width of the initial block [m]
H: 1.0               # initial block height [m]
domain: 8.0          # the floor spans -domain .. domain [m]
rho0: 1000.0         # density [kg/m^3]
nu: 10.0             # kinematic viscosity [m^2/s] (Re << 1 for the similarity law)
g: 9.81              # gravity [m/s^2]
t_end: 10.0          # end time [s]
