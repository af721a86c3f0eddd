"""The ``flair-rec`` command line (Typer). Commands are thin: parse, call the library, report."""
