# Cell-list neighbour search (sort and scatter) with a Verlet skin.
skin: 0.15             # Verlet skin as a fraction of the kernel support; the list is rebuilt
                       # when a particle has moved more than skin/2
sort: true             # reorder particles by cell at each rebuild (memory locality)
max_candidates: 4000000  # candidate pairs per chunk during a build (bounds memory)
