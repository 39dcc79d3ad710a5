"""Layer base: errors, numbers read from outside, files, the state order, numba's lazy @njit, set-up."""
