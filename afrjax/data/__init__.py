"""Data: event logs and scenarios."""
