# Cell-list neighbour search (sort and scatter) with a Verlet skin.
skin: 0.15             # Verlet skin as a fraction of the kernel support; the list is rebuilt
                       # when a particle has moved more than skin/2
sort: true             # reorder particles by cell at each rebuild (memory locality)
max_candidates: 4000000  # candidate pairs per chunk during a build (bounds memory)
out_of_domain: remove  # remove | error: fluid particles that leave the domain (a splash over
                       # a wall) are removed and counted, or stop the run
max_lost: 0.01         # fraction of the fluid that may be removed before the run stops
