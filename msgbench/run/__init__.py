"""Running a suite: the Ray driver, the stages its workers run, artefacts as bytes, what the
run writes, its progress and its measured rates."""
