# Body-force-driven channel flow between plates y = 0 and y = L (Morris et al. 1997).
name: poiseuille     # scene builder name (fixed for this file)
dim: 2               # 2 or 3 (periodic in x and z)
dx: 5.0e-5           # particle spacing [m]
L: 1.0e-3            # channel width [m]
F: 2.0e-4            # body force per unit mass along x [m/s^2]
nu: 1.0e-6           # kinematic viscosity [m^2/s]
rho0: 1000.0         # density [kg/m^3]
t_end: 1.0           # end time [s] (steady after ~ L^2 / nu)
