"""Benchmarks beside the controller; CasADi (the `bench` extra) is imported only by `reference`."""
