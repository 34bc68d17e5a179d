"""Reliability tests: malformed-input fuzzing, serialization round trips, determinism."""
