"""cablegrad.renderers: built-in plugins (see docs/plugins.md)."""
