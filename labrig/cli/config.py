"""``labrig config``: the configuration's key reference and JSON Schema, from the validating model."""

from __future__ import annotations

import click


@click.command("config", short_help="Print the configuration reference or schema.")
@click.option("--reference", "what", flag_value="reference", default=True,
              help="Every rig.yaml key with type, unit, default, allowed range and meaning "
                   "(Markdown: docs/configuration.md).")
@click.option("--schema", "what", flag_value="schema",
              help="The JSON Schema of rig.yaml, for editors (docs/rig-config.schema.json).")
def config(what: str) -> None:
    """Print the rig configuration's reference (default) or its JSON Schema.

    Both are generated from rigcore/config.py, the code that validates a rig.yaml, so
    they say exactly what `labrig acquire --config` accepts. To point an editor at the
    schema (VS Code's YAML extension), put this first line in rig.yaml:
    `# yaml-language-server: $schema=PATH/TO/docs/rig-config.schema.json`.
    """
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from rigcore.configdoc import json_schema_text, reference_markdown

    click.echo(reference_markdown() if what == "reference" else json_schema_text(), nl=False)
