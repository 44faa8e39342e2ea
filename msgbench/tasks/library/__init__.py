"""One module per task; each registers its TaskSpec on import."""
