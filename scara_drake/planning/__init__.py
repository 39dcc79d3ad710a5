"""Layer planning: task space (waypoints -> a joint reference, IK and Toppra on the robot's model)."""
