"""The plant: air charge, mixing, sensor and the event model."""
