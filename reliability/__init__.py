"""Reliability proof of tasa-data: fuzzing, fault injection, crash trials and the soak run (see docs/reliability.md)."""
