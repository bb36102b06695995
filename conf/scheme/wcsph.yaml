# Explicit weakly compressible SPH: delta-SPH, Tait EOS, kick-drift-kick.
name: wcsph          # scheme name (fixed for this file)
c0_factor: 10.0      # artificial sound speed c0 = c0_factor * scene velocity scale
eos: tait            # tait | linear
gamma: 7.0           # Tait exponent
delta: 0.1           # delta-SPH density diffusion coefficient (0 = off)
delta_form: antuono  # antuono (renormalised gradient term) | molteni
artificial_viscosity: 0.0  # Monaghan artificial viscosity coefficient alpha (0 = off)
cfl: 0.25            # acoustic CFL number for the adaptive time step
dt: null             # fixed time step [s]; null = adaptive (CFL, viscous, body-force limits)
no_slip: true        # true: no-slip walls; false: free slip
density: continuity  # continuity (with delta-SPH; free surfaces) | summation (no free surface)
shifting: null       # particle shifting coefficient A (0 = off); null = 2 without a free surface, else 0
p_background: 0.0    # background pressure [Pa] in the momentum equation (no free surface only)
compile: false       # fused per-pair kernels on a padded neighbour table (torchsph.fused),
                     # compiled by torch.compile: 4x faster steps on CPU (1.6e5 particles),
                     # after a one-off compile of 20-40 s; needs operators=standard and
                     # density=continuity
operators: standard  # standard (conservative symmetric pressure gradient, Morris viscosity) |
                     # corrected (L_i gradient, Fatehi-Manzari Laplacian) | second_order (FI)
