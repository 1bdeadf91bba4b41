"""Readers and writers, one module per format, and registries that pick the reader from the file."""


class ReaderWarning(UserWarning):
    """Input a reader reads past, with a note naming the file and the line (a log's last record cut short):
    issued with :func:`warnings.warn`; the CLI prints each as one ``warning:`` line."""
