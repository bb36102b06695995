# Start-up Couette flow: plate y = 0 at rest, plate y = L moving at V0 along x; periodic in x.
name: couette        # scene builder name (fixed for this file)
dim: 2               # 2 only
dx: 5.0e-5           # particle spacing [m]
L: 1.0e-3            # gap between the plates [m]
V0: 2.5e-5           # velocity of the top plate [m/s]
nu: 1.0e-6           # kinematic viscosity [m^2/s]
rho0: 1000.0         # density [kg/m^3]
t_end: 1.0           # end time [s] (steady after ~ L^2 / nu)
