"""The live scanner: the service (worker thread) and its backends."""
