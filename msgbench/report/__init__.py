"""Tables, plots and reports from results files (never imports torch models)."""
