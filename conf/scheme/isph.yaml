# Projection incompressible SPH (Cummins & Rudman 1999; Shao & Lo 2003): predictor, pressure
# Poisson equation (solved with the `solver` group, default multigrid-PCG), correction.
name: isph                 # scheme name (fixed for this file)
density_relaxation: 0.0    # density-invariance relaxation (Asai et al. 2012) in [0, 1]; 0 = divergence-free source only
density: continuity        # continuity (accumulated discrete compression) | summation (kernel sum, Asai's form)
kernel_correction: true    # Bonet-Lok corrected gradient and divergence (exact for linear fields)
viscosity: explicit        # explicit (dt <= 0.125 h^2/nu) | implicit (backward Euler, no viscous dt limit)
no_slip: true              # true: no-slip walls; false: free slip
cfl: 0.25                  # advective CFL number: dt <= cfl h / |u|max
dt: null                   # fixed time step [s]; null = adaptive (CFL, viscous, body-force limits)
u_floor: 0.1               # CFL velocity floor as a fraction of the scene velocity scale
surface_method: divergence # free-surface detection: divergence (position divergence) | number_density
surface_threshold: null    # detection threshold; null = the method's default for the dimension
surface_offset: 0.5        # surface Dirichlet p = rho0 |g.n| offset*dx (surface half a spacing above the particle); 0 = p = 0
shifting: null             # particle shifting coefficient A (0 = off, |dr| <= 0.1 dx per step); null = scene default (1 where the scene is disordering: dam_break, taylor_green; else 0)
shifting_correction: false # Taylor-correct the velocity to the shifted position, u += (grad u) . dr (Lind et al. 2012)
operators: standard        # standard: Morris viscous Laplacian, (corrected) difference gradient/divergence | corrected: + Fatehi-Manzari viscous Laplacian | second_order: + full-inverse (Asai et al. 2023) gradient and divergence; the PPE matrix stays the SPD Morris Laplacian
surface_extrapolation: gravity  # pressure gradient for the air ghosts / surface value: gravity (rho0 (g + nu lap u); default) | lagged (previous step: with mirrored walls it fed back into a wall impact, P* -5e5 within 4 steps at dx 1 cm, dt 1e-4) | none (truncated support, p_s from g)
wall_guard: 0.8            # no-penetration guard: fluid closer than this x dx to a wall particle loses its velocity into the wall (0 = off)
anchor_radius: 0.9         # PPE: components of unknowns tied to the surface only by pairs farther apart than this x the support (conductance ~1e-4 of a row) are pinned to p = 0 like isolated droplets (their pressure would be their net source over that conductance); in [0.5, 1], 1 = exact connectivity only
walls: null                # mirror: p_w = p_i + rho0 f_w.(x_w - x_i) seen from each fluid particle, fluid-only matrix | active: wall particles next to the fluid are PPE unknowns (Shao & Lo; their partial-support source lifts a surge front off the bed: a quarter of the measured Lobovsky impact impulse at dx 5 mm, mirror 0.9-1.26x) | null: mirror with operators=standard, active with the consistent sets (they need the wall pressure as a field)
pressure_gradient: difference  # difference: (corrected) difference form, exact for linear p | sum: sum_j V_j (p_i + p_j) gradW (= -D^T; needs p >= 0: tensile-unstable for negative p)
time_integration: midpoint # midpoint: x^{n+1/2} = x^n + dt/2 u^n, PPE and correction there, x^{n+1} = x^{n+1/2} + dt/2 u^{n+1} (Lind et al. 2012) | euler: PPE at x^n, x^{n+1} = x^n + dt u^{n+1} | verlet (opt-in, second order in time): u^{n+1/2} = u^n + dt/2 a^n (a^n = f^n - grad q^n / rho0 stored from the last step, q = mean of its two pressures), x^{n+1} = x^n + dt u^{n+1/2}, PPE and correction with dt/2 at x^{n+1}: the velocity is divergence-free on the positions it is reported on (torchsph.schemes.isph.time; Taylor-Green Re 100, operators=second_order, CFL step, t = 1, dx 0.05 / 0.025 / 0.0125: with shifting_correction=true - / 4.7e-3 / 2.0e-4 (dx 0.05 did not finish: the step collapsed; midpoint blows up at 0.025), without 0.337 / 0.0121 / 0.0064 (order 0.9 between the finer two; midpoint 0.108 / 0.044 / 0.019, order 1.2); one-off, no pressure in the first kick)
correction_cond_max: null  # Bonet-Lok rows whose condition number ||B|| ||B^-1|| / d exceeds this use the plain kernel gradient (supports squeezed into lines: Taylor-Green hyperbolic points, thin splash sheets); 0 = determinant test only; null = 10 (without the guard the Lobovsky splash fragmented after t* = 5.7 at dx 5 mm: 5 % of the particles removed as spray by t* = 7.2, speeds 35-47 m/s; with it 0.1 % removed to t* = 8, speeds <= 6.5 m/s)
