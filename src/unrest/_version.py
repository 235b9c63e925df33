"""The package version, in a module of its own so that low modules (checkpoints) can read it
without importing the package root."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("unrest")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0+unknown"
