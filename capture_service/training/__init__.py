"""Training-side code (needs the `train` extra: torch). The runtime never imports this package."""

__all__: list[str] = []
