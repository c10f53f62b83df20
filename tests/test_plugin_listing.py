"""`cablegrad plugins` lists robot generators (the documented hook `cablegrad_generators` had no
listing) and each renderer's coverage; `--json` has them too."""

from __future__ import annotations

import json

import cablegrad as cg
from cablegrad.cli.main import main
from cablegrad.plugin import registry


def wavy(*, length: float = 0.1, waves: int = 3, **extra):
    """A test generator (never called here).

    Its second paragraph is not part of the listing."""
    raise AssertionError("listing a generator must not call it")


class GeneratorPlugin:
    @cg.hookimpl
    def cablegrad_generators(self):
        return {"wavy": wavy, "builtin-callable": len}


def test_the_builtin_generators_are_listed_with_their_parameters():
    rows = {g["name"]: g for g in registry.describe()["generators"]}
    assert {"beam", "trunk", "starfish"} <= set(rows)
    assert rows["beam"]["callable"] == "cablegrad.scene.generators.beam"
    assert {"size", "cells", "cable_offset"} <= set(rows["beam"]["parameters"])
    assert rows["beam"]["doc"].startswith("A rectangular beam")


def test_a_plugin_generator_is_listed_in_the_table_and_the_json(capsys):
    name = cg.register(GeneratorPlugin(), name="generator-listing")
    try:
        assert main(["plugins"]) == 0
        out = capsys.readouterr().out
        generators = out.split("generators:\n", 1)[1].split("plugins:\n", 1)[0]
        assert "  wavy         params length, waves\n" in generators, generators
        assert "builtin-callable" in generators and "beam" in generators
        renderers = out.split("renderers:\n", 1)[1].split("objectives:\n", 1)[0]
        assert "coverage hard+smooth" in renderers, renderers
        assert main(["plugins", "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        rows = {g["name"]: g for g in info["generators"]}
        assert rows["wavy"] == {"name": "wavy", "callable": f"{__name__}.wavy",
                                "parameters": ["length", "waves"],
                                "doc": "A test generator (never called here)."}
        assert {r["name"]: r["coverages"] for r in info["renderers"]}["torch"] == \
            ["hard", "smooth"]
    finally:
        cg.unregister(name)
