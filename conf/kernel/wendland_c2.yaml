# Wendland C2 with support 2h.
name: wendland_c2      # cubic_spline | wendland_c2 | quintic_spline
h_factor: 1.5          # smoothing length h = h_factor * dx (1.2 under-resolves: docs/numerics.md)
