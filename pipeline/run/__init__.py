"""The staged pipeline every command runs: config, stages, stage cache, batch."""
