"""Pure analysis of particle states: toroidal (r, z) coarse graining, the termination locus and its
fits, the shear-band profile. Arrays in, arrays out: no files (no h5py) and no argument parsing.
"""
