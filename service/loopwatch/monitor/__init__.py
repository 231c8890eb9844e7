"""One loop's rules, with no I/O: the data-quality gate, the ISA-18.2 alarm life cycle,
commissioning and the :class:`LoopRunner` that holds them together. The daemon feeds it decoded
samples and publishes what it returns."""
