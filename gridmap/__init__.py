"""Grid math shared by agents and merger: lattice grids, cell model, kernels, I/O, scoring."""
