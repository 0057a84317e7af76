"""Real SUMO scenarios."""
