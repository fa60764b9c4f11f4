"""stages.pusht."""
