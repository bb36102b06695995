# 2D Taylor-Green vortex in a periodic unit box; amplitude decays as exp(-2 nu k^2 t).
name: taylor_green   # scene builder name (fixed for this file)
dim: 2               # 2 only
dx: 0.02             # particle spacing [m]
L: 1.0               # box side [m]
U: 1.0               # velocity amplitude [m/s]
Re: 100.0            # Reynolds number U L / nu (sets nu unless nu is given)
nu: null             # kinematic viscosity [m^2/s]; null: U L / Re
rho0: 1.0            # density [kg/m^3]
t_end: 1.0           # end time [s]
disorder: 0.0        # initial random displacement, fraction of dx
seed: 0              # random seed for the disorder
