"""Readers and writers, one module per format, and registries that pick the reader from the file."""
