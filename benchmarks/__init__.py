"""Benchmarks (not tests): `make bench`; each writes its record to docs/benchmarks/."""
