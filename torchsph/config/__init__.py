"""Configuration: keys declared once (:mod:`.keys`), a composed config checked (:mod:`.validate`).

This package's ``__init__`` imports only the leaf :mod:`.keys` (scheme and solver modules
import it for their key tables); ``torchsph.config.validate.validate`` checks a whole config.
"""

from ..errors import ConfigError
from .keys import Key, has_free_surface

__all__ = ["ConfigError", "Key", "has_free_surface"]
