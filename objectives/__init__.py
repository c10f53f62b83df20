"""cablegrad.objectives: built-in plugins (see docs/plugins.md)."""
