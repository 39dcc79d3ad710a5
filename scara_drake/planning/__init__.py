"""Layer planning: task space (waypoints -> a joint reference, Toppra) and the pick-and-place cycle."""
