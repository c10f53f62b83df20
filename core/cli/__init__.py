"""The ``cablegrad`` command line."""
