"""Errors an operator can fix. The CLI prints their message alone, without a traceback."""

__all__ = ["ConfigError", "DeviceError", "ModelError", "UserError"]


class UserError(Exception):
    """Bad input: a config, a file, a device. The message names what is wrong and how to fix it."""


class ConfigError(UserError):
    """A configuration file that cannot be loaded or does not validate."""


class DeviceError(UserError):
    """A camera that cannot be found or opened."""


class ModelError(UserError):
    """A denoiser model file or model card that cannot be used."""
