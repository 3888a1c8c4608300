"""omnijax: differentiable models and identification of N-roller-wheel robots."""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("omnijax")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"
