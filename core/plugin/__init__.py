"""The plugin system: the three stage interfaces, the hook specifications, the registry (with
construction by name) and the built-in plugins' registration."""
