"""The ``mindvla`` command: argument parsing only; every subcommand calls the library."""
