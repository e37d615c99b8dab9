"""Model versus measurement: compare, locate, explain, add, re-fit."""
