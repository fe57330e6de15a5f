"""Synchronised recordings on disk: a crash-safe writer and a reader (docs/recording-format.md)."""

__all__: list[str] = []
