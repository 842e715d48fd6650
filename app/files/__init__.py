"""Files: atomic writes, NPY/NPZ reading and writing, and the data sets of DH matrices."""
