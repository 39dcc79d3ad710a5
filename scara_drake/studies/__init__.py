"""Layer studies: many runs: specs, execution, the cache, the sweeps, the paper's tables and claims."""
