"""Layer perf: measurement of the loops (scara-drake bench, the per-callback profile)."""
