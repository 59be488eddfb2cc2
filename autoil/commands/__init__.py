"""One module per ``autoil`` command that lives in the top layer (``autoil/cli.py``'s table names
each): run, status, episodes, formats, eval, viewer, view, plot. Each has ``main(argv) -> int``."""
