"""Which OmegaConf resolvers a config may call before its values are recorded.

A config's values end up in files (a checkpoint's ``config.yaml``, ``results.json``, ``deploy.json``, the
report): a resolver that reads outside the config (``${oc.env:VAR}`` copies an environment variable,
``oc.decode`` and custom resolvers run code on strings) would copy what it reads into them, or make a file
mean something else on another machine. So a config read from a file, and the config a recipe composes
(its yaml files and command line), may refer only to its own keys (``${seed}``) and ``SAFE_RESOLVERS``;
``check_resolvers`` refuses anything else before a value is resolved (docs/reliability.md).
"""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from colaflow.errors import ConfigError

SAFE_RESOLVERS = ("oc.select",)
"""Resolvers that read the config's own values only."""


def resolvers_called(value: str) -> list[str]:
    """The resolver names an interpolation string calls (``${oc.env:A,${b}}`` -> ``['oc.env']``)."""
    from omegaconf.grammar.gen.OmegaConfGrammarParser import OmegaConfGrammarParser
    from omegaconf.grammar_parser import parse

    found: list[str] = []

    def walk(node) -> None:
        if isinstance(node, OmegaConfGrammarParser.InterpolationResolverContext):
            found.append(node.resolverName().getText())
        for child in node.getChildren() if hasattr(node, "getChildren") else ():
            walk(child)

    walk(parse(value))
    return found


def check_resolvers(raw: Any, source: str, *, fix: str, error: type[Exception] = ConfigError, where: str = "") -> None:
    """Refuse any interpolation in ``raw`` (a config or a plain container of one, unresolved) that calls a
    resolver outside ``SAFE_RESOLVERS``, naming ``source`` and the key; ``fix`` says what to do instead."""
    if isinstance(raw, (DictConfig, ListConfig)):
        raw = OmegaConf.to_container(raw, resolve=False)
    items = raw.items() if isinstance(raw, dict) else enumerate(raw) if isinstance(raw, list) else ()
    for key, value in items:
        name = f"{where}.{key}" if where else str(key)
        if isinstance(value, (dict, list)):
            check_resolvers(value, source, fix=fix, error=error, where=name)
        elif isinstance(value, str) and "${" in value:
            try:
                bad = [r for r in resolvers_called(value) if r not in SAFE_RESOLVERS]
            except Exception as err:  # omegaconf's grammar error
                raise error(f"{source}: {name}={value!r} is not a valid interpolation ({err}); {fix}") from None
            if bad:
                raise error(f"{source}: {name}={value!r} calls the resolver {bad[0]!r}, which reads outside the config "
                            f"and would copy what it reads into the run's files (only its own keys, ${{key}}, and "
                            f"{', '.join(SAFE_RESOLVERS)} are resolved); {fix}")


def check_recipe_config(cfg: DictConfig) -> None:
    """A recipe's first check, before any value is read: its composed config (yaml files and command line) calls
    no resolver outside ``SAFE_RESOLVERS`` (``${oc.env:X}`` is a ``ConfigError``)."""
    check_resolvers(cfg, "the run config", fix="write the value itself (the shell expands $VAR on a command line)")
