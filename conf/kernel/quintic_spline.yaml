# Quintic spline (Morris 1997) with support 2h.
name: quintic_spline   # cubic_spline | wendland_c2 | quintic_spline
h_factor: 1.3          # smoothing length h = h_factor * dx (support radius 2h)
