"""stages.maze."""
