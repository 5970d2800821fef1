"""covgs shared layer: wire format, message types, key expressions, bus helpers, geometry."""

__version__ = "0.1.0"
