"""typer commands: thin shells over library functions."""
