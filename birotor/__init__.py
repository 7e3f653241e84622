"""The ``birotor`` command line and shared helpers."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("birotor")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.1.0+src"
