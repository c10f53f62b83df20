"""cablegrad.backends: built-in plugins (see docs/plugins.md)."""
