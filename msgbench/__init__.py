"""msgbench."""
