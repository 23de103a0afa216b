"""The one exception type msg_adapters raises for malformed or unsupported input."""
from __future__ import annotations


class AdapterError(ValueError):
    """A message (or array) cannot be converted; the text names the field and its values."""
