# What the run writes under its run folder.
every: 0.02          # simulated seconds between frames (0 = only first and last)
checkpoint_every: 0.2  # simulated seconds between checkpoints (0 = only at the end)
fields: [x, v, p, rho, kind, id]   # per-frame datasets: x v p rho kind id m, speed (|v|), T (temperature, scheme=stokes)
progress: true       # show a progress bar
name: null           # HDF5 file stem; null = the scene name
max_steps: null      # stop after this many steps (null = run to scene.t_end)
probe_every: 5.0e-4  # simulated seconds between probe samples (scenes with probes: dam_break
                     # sensors S1-S4, gauges H1-H4, front); 0 = every step
per_rank: false      # > 1 rank: each rank writes <name>.rank<r>.h5 (its own particles, no gather)
                     # and rank 0 an assembling <name>.xdmf; false: one <name>.h5 (rank 0)
overwrite: false     # true: a run into a hydra.run.dir holding a finished run (<name>.h5 or
                     # checkpoint.pt) replaces it; false: refused (exit 2) unless the run
                     # continues that folder's own checkpoint (restart=<dir>/checkpoint.pt)
picture: true        # write <name>.png of the last frame at the end of the run
