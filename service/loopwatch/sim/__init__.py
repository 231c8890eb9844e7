"""Simulated plants for tests, benchmarks and the demo: closed loops under PI control with
references, faults and actuators."""
