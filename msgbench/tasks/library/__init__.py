"""One module per task, each defining its TaskSpec as ``SPEC`` (``tasks.registry`` loads them)."""
