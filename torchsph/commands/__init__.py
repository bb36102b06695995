"""The command line's subcommands beside a run: the help page, ``--version``, ``list`` (the
config groups' options) and ``export`` (a run's series as CSV)."""
