"""Many recordings: discovery, the resumable manifest, executors (one process, worker processes, Ray),
the fleet report."""
