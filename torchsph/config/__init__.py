"""Configuration: keys declared once (:mod:`.keys`), a composed config checked (:mod:`.validate`).

The keys module is a leaf that scheme modules import for their ``CONFIG_KEYS``; the validator
looks schemes up through :mod:`torchsph.schemes.registry`, which imports no scheme module
until asked for one.
"""

from ..errors import ConfigError
from .keys import Key, has_free_surface
from .validate import validate

__all__ = ["ConfigError", "Key", "has_free_surface", "validate"]
