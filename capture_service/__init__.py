"""capture-service: live multi-camera depth capture, denoising and publishing over Zenoh."""

__all__ = ["__version__"]

__version__ = "0.1.0"
