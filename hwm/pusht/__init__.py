"""hwm.pusht."""
