# Cubic B-spline (Monaghan & Lattanzio 1985) with support 2h.
name: cubic_spline     # cubic_spline | wendland_c2 | quintic_spline
h_factor: 1.2          # smoothing length h = h_factor * dx
