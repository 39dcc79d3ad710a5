"""Layer studies: many runs: specs, execution, the cache, the sweeps, the paper's tables and claims, and
the pick-and-place cycle."""
