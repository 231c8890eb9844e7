"""Command-line clients of the loopwatch daemon: plant publisher, alarm watcher, registrar, status.

Each module is runnable as ``python clients/<name>.py`` and importable as ``clients.<name>``
with a ``cli(argv=None) -> int`` entry point and a ``main(conf, ...)`` function that does the
work on a Zenoh configuration.
"""
