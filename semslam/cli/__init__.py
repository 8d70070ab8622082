"""The ``semslam`` command line: one small module per command in ``semslam.cli.commands``."""
