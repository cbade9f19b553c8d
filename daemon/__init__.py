"""mocapd.daemon: CLI, config schema, pipeline orchestration, sinks, metrics, service."""
