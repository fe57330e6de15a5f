"""capture-service: live multi-camera depth capture, denoising and publishing over Zenoh."""

__version__ = "0.1.0"
