"""Layer kernels: the per-sample arithmetic (numba), written once, and its compiled-ahead provider."""
