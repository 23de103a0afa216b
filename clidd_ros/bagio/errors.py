"""The one exception type of bag reading and writing."""
from __future__ import annotations


class BagError(Exception):
    """A bag that cannot be read or written; the text names the bag and what is wrong."""
