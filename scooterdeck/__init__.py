"""The ``scooterdeck`` command line, above both ``core`` (the vehicle side) and ``server`` (the network side)."""
