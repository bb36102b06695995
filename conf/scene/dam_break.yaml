# Lobovsky et al. (2014) dam break (2D), H = 0.3 m column in a 1.61 m x 0.6 m tank.
name: dam_break      # scene builder name (fixed for this file)
dim: 2               # 2 (quasi-2D tank) or 3 (tank `width` wide)
dx: 0.01             # particle spacing [m]; the report's case uses 0.0025
H: 0.3               # water column height [m] (Lobovsky: 0.3 or 0.6)
L: 0.6               # water column length [m]
tank_length: 1.61    # tank inner length [m]
tank_height: 0.6     # tank inner height [m] (walls up to here)
width: 0.15          # tank width in 3D [m]
rho0: 1000.0         # reference density [kg/m^3]
nu: 1.0e-6           # kinematic viscosity [m^2/s]
g: 9.81              # gravity [m/s^2]
t_end: 1.0           # end time [s] (t* = t sqrt(g/H); t* = 8 is 1.40 s for H = 0.3)
