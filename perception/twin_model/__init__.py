"""The TCN trained on the physics twin's own strokes (perceives the simulated station)."""
