"""Layer estimation: the H-infinity Kalman filter (a LeafSystem)."""
