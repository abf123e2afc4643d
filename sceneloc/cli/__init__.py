"""The ``sceneloc`` command: one module per subcommand over the Python API."""
