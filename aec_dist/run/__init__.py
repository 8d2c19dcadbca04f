"""The launch, driver side: the worker pool, the launcher that owns a run, its console and tests."""
