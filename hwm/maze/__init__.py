"""hwm.maze."""
