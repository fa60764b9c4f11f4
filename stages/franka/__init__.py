"""stages.franka: the simulated Franka arm (paper §4.1): play data, tasks, sweep, report."""
