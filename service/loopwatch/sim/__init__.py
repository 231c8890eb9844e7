"""Simulated plants for tests, benchmarks and the demo: ``plants`` (closed loops under PI control,
the paper's DC motor and plants of other kinds, re-exporting the rest), ``references``
(set-point signals), ``faults``, ``actuators`` (stiction, backlash), ``catalog`` (one-line loop
descriptions and their registry entries), ``regulation`` (a loop in regulation with a coloured
disturbance) and ``assess_cases`` (the simulated cases of the loop assessments)."""
