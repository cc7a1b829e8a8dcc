"""Benchmark programs: `csil-ros bench <name> [--json]`, one JSON object as the last line."""
