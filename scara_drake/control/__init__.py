"""Layer control: Riccati, tuning, the controller registry and the controllers (LeafSystems)."""
