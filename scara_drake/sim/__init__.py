"""Layer sim: one run: the scenario, the station and its systems, the closed loop, simulate, the LCM link."""
