"""Layer robot: URDF, parameters, Drake's plant, the model, kinematics, cross-checks, joint references."""
