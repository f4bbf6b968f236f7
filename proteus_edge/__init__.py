"""proteus-edge: on-device two-stage visual localization (ProteusVPR) for ship inspection."""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("proteus-edge")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0+src"
