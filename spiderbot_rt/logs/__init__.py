"""Session logs: the MCAP recorder thread, JSON schemas, recovery of unfinished files, replay."""
