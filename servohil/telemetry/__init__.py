"""Recording (MCAP), reading, rerun streaming and replay of runs."""
