"""The documentation holds: every command it shows parses against the real command lines, every
relative link resolves, every page is reachable from the README, the README stays a front door,
and no text points to something outside the repository.

The commands are parsed, not run: the parsers are built once from ``scanctl.cli.main.parser``
and ``plant_sim.cli.parser`` and every ``scanctl ...`` / ``plant-sim ...`` /
``python -m scanctl.cli ...`` line of a ```` ```sh ````, ```` ```bash ````, ```` ```shell ```` or
```` ```console ```` block goes through ``parse_args``: an unknown subcommand, an unknown flag, a
bad choice or a value of the wrong type fails. ``python bench/X.py`` must name a file that exists.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
PAGES = sorted((REPO / "docs").glob("*.md"))
DOCS = [README, *PAGES]
README_MAX_LINES = 250

SHELL_BLOCK = re.compile(r"^```(sh|bash|shell|console)[ \t]*\n(.*?)^```", re.M | re.S)
ANY_BLOCK = re.compile(r"^```.*?^```", re.M | re.S)
INLINE_CODE = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
SEPARATORS = {"&&", "||", ";", "|", "&", "|&", ";;", "(", ")"}
REDIRECTS = {">", ">>", "<", "<<", ">&", "<&", "&>"}
ENV_ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")


# ----- reading commands out of a page ----------------------------------------------------------

def shell_blocks(text: str) -> Iterator[tuple[str, str]]:
    """``(language, body)`` of every fenced shell block."""
    for m in SHELL_BLOCK.finditer(text):
        yield m.group(1), m.group(2)


def tokenize(line: str) -> list[str]:
    """Shell words and operators of one logical line, comments dropped (raises on an open quote)."""
    lex = shlex.shlex(line, posix=True, punctuation_chars=True)
    lex.whitespace_split = True
    lex.commenters = "#"
    return list(lex)


def logical_lines(lang: str, body: str) -> Iterator[list[str]]:
    """The token lists of a block's commands: continuations joined, quoted strings over several
    lines joined, a console block's ``$ `` prompts only."""
    pending = ""
    for raw in body.splitlines():
        line = raw.rstrip()
        if not pending:
            if lang == "console":
                if not line.startswith("$ "):
                    continue
                line = line[2:]
            if not line.strip() or line.lstrip().startswith("#"):
                continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        pending += line
        try:
            tokens = tokenize(pending)
        except ValueError:  # a quoted string goes on on the next line
            pending += "\n"
            continue
        pending = ""
        yield tokens
    if pending:
        yield tokenize(pending)  # an unterminated quote is an error worth seeing


def commands(tokens: list[str]) -> Iterator[list[str]]:
    """The simple commands of a line (split at ``&&``, ``|``, ``;``, ``&``), without leading
    ``VAR=value`` assignments and redirections."""
    cmd: list[str] = []
    skip = False
    for tok in [*tokens, ";"]:
        if skip:
            skip = False
            continue
        if tok in SEPARATORS:
            if cmd:
                yield cmd
            cmd = []
        elif tok in REDIRECTS or re.fullmatch(r"\d?[<>]{1,2}&?\d*", tok):
            skip = not re.search(r"&\d$", tok)
        elif not cmd and ENV_ASSIGNMENT.match(tok):
            continue
        else:
            cmd.append(tok)


# ----- the parsers -----------------------------------------------------------------------------

class ParseFailure(Exception):
    pass


def _strict(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``p`` and every subparser raise :class:`ParseFailure` instead of exiting."""
    def error(message: str, _prog: str = p.prog):
        raise ParseFailure(f"{_prog}: {message}")
    p.error = error  # type: ignore[method-assign]
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in set(action.choices.values()):
                _strict(sub)
    return p


@pytest.fixture(scope="module")
def check() -> Callable[[str], list[str]]:
    from plant_sim.cli import parser as plant_parser
    from scanctl.cli.main import parser as scanctl_parser

    return checker(_strict(scanctl_parser()), _strict(plant_parser()))


def checker(scanctl: argparse.ArgumentParser, plant: argparse.ArgumentParser) -> Callable[[str], list[str]]:
    """A function from a page's text to the errors of its shell blocks' commands."""
    def parse(p: argparse.ArgumentParser, args: list[str]) -> str | None:
        try:
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                p.parse_args(args)
        except ParseFailure as exc:
            return str(exc)
        except SystemExit as exc:  # --help, --version
            return None if exc.code in (0, None) else f"exit {exc.code}"
        return None

    def one(cmd: list[str]) -> str | None:
        prog, args = Path(cmd[0]).name, cmd[1:]
        if prog == "scanctl":
            return parse(scanctl, args)
        if prog == "plant-sim":
            return parse(plant, args)
        if re.fullmatch(r"python(3(\.\d+)?)?", prog) and args:
            if args[:2] in (["-m", "scanctl.cli"], ["-m", "scanctl"]):
                return parse(scanctl, args[2:])
            if args[:2] == ["-m", "plant_sim.cli"]:
                return parse(plant, args[2:])
            if args[0].startswith("bench/") and not (REPO / args[0]).is_file():
                return f"no such file: {args[0]}"
        return None

    def errors(text: str) -> list[str]:
        out = []
        for lang, body in shell_blocks(text):
            try:
                lines = list(logical_lines(lang, body))
            except ValueError as exc:
                out.append(f"unparseable shell line in block {body[:60]!r}: {exc}")
                continue
            for tokens in lines:
                for cmd in commands(tokens):
                    err = one(cmd)
                    if err:
                        out.append(f"{shlex.join(cmd)}\n    -> {err}")
        return out

    return errors


# ----- the checker catches what it should ------------------------------------------------------

def test_a_bad_flag_an_unknown_subcommand_and_a_bad_choice_fail(check):
    bad = ("```sh\n"
           "scanctl run --no-such-flag\n"
           "scanctl frobnicate configs/jobs/paper-raster.yaml\n"
           "scanctl run --backend nowhere --json\n"
           "scanctl identify --rate-hz fast -o m.npz\n"
           "plant-sim serve --no-such-flag\n"
           "python bench/no_such_bench.py\n"
           "```\n")
    errs = check(bad)
    assert len(errs) == 6, errs
    assert "--no-such-flag" in errs[0] and "unrecognized arguments" in errs[0]
    assert "invalid choice: 'frobnicate'" in errs[1]
    assert "invalid choice: 'nowhere'" in errs[2]
    assert "invalid float value" in errs[3]
    assert "no_such_bench.py" in errs[5]


def test_continuations_comments_env_prefixes_pipes_and_prompts_are_handled(check):
    good = ("```bash\n"
            "# a comment line\n"
            "SCANCTL_CACHE=/tmp/c scanctl run configs/jobs/paper-raster.yaml \\\n"
            "    --backend sim --json | python3 -m json.tool   # trailing comment\n"
            "python3 -m venv .venv && .venv/bin/pip install -q -e . && .venv/bin/scanctl run\n"
            "scanctl daemon --scanner configs/scanner-sil.yaml &\n"
            "sqlite3 results/jobs.db \"select job_id,\n  state from jobs\"\n"
            "rerun run.rrd\n"
            "```\n"
            "```console\n$ scanctl status --json\nno prompt: output, not a command --bogus\n```\n"
            "```yaml\nscanctl: not a shell block --bogus\n```\n")
    assert check(good) == []
    # the same lines with a bad flag in each place are caught: after a continuation, in a chain,
    # behind an env prefix, before a pipe, after a prompt
    for bad in ("```sh\nscanctl run \\\n  --bogus\n```\n",
                "```sh\npython3 -m venv .venv && .venv/bin/scanctl run --bogus\n```\n",
                "```sh\nA=1 B=2 scanctl run --bogus\n```\n",
                "```sh\nscanctl run --bogus | head\n```\n",
                "```console\n$ python -m scanctl.cli run --bogus\n```\n"):
        assert len(check(bad)) == 1, bad


# ----- the documentation -----------------------------------------------------------------------

@pytest.mark.parametrize("page", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_every_command_shown_parses_against_the_cli(check, page):
    errs = check(page.read_text())
    assert not errs, "\n".join(errs)


def links(page: Path) -> Iterator[str]:
    text = INLINE_CODE.sub("", ANY_BLOCK.sub("", page.read_text()))
    for m in LINK.finditer(text):
        yield m.group(1)


def anchors(page: Path) -> set[str]:
    """GitHub's anchors of a page's headings."""
    text = ANY_BLOCK.sub("", page.read_text())
    out = set()
    for m in re.finditer(r"^#+\s+(.*)$", text, re.M):
        slug = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower().replace("`", ""))
        out.add(slug.replace(" ", "-"))
    return out


def local_target(page: Path, link: str) -> tuple[Path, str] | None:
    if re.match(r"^[a-z][a-z0-9+.-]*:", link) or link.startswith("#"):
        return None
    path, _, anchor = link.partition("#")
    return (page.parent / path).resolve(), anchor


@pytest.mark.parametrize("page", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_resolves(page):
    broken = []
    for link in links(page):
        target = local_target(page, link)
        if target is None:
            continue
        path, anchor = target
        if not path.exists():
            broken.append(link)
        elif anchor and path.suffix == ".md" and anchor not in anchors(path):
            broken.append(f"{link} (no heading '{anchor}')")
    assert not broken, f"{page.name}: {broken}"


def test_every_docs_page_is_reachable_from_the_readme():
    seen, todo = {README.resolve()}, [README]
    while todo:
        page = todo.pop()
        for link in links(page):
            target = local_target(page, link)
            if target and target[0].suffix == ".md" and target[0].is_file() and target[0] not in seen:
                seen.add(target[0])
                todo.append(target[0])
    unreached = [p.name for p in PAGES if p.resolve() not in seen]
    assert not unreached, f"not reachable from README.md: {unreached}"


def test_the_readme_is_a_front_door():
    n = len(README.read_text().splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines (at most {README_MAX_LINES})"


def test_the_readme_test_command_is_what_ci_runs():
    """``.ci/run`` runs the README's test command verbatim."""
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    command = ci[ci.index("# --- the README's test command, verbatim ---") + 1]
    assert f"```sh\n{command}\n```" in README.read_text()


FILE_REF = re.compile(r"`((?:scanctl|plant_sim|drivers|bench|tests|configs|docs|examples)/[\w./-]*\w)`")


@pytest.mark.parametrize("page", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_files_named_in_the_docs_exist(page):
    missing = sorted({m.group(1) for m in FILE_REF.finditer(page.read_text())
                      if "." in Path(m.group(1)).name and not (REPO / m.group(1)).exists()})
    assert not missing, f"{page.name} names files that do not exist: {missing}"


def source_files() -> list[Path]:
    packages = ("plant_sim", "drivers", "scanctl", "bench", "tests")
    return [p for pkg in packages for p in (REPO / pkg).rglob("*.py")]


def test_module_references_in_docstrings_resolve():
    """Every ``:mod:`` a docstring cites is a module of the repository (or outside the project)."""
    bad = []
    for path in source_files():
        rel = path.relative_to(REPO)
        here = list(rel.parent.parts)
        for m in re.finditer(r":mod:`~?([\w.]+)`", path.read_text()):
            name = m.group(1)
            if name.startswith("."):
                dots = len(name) - len(name.lstrip("."))
                parts = here[:len(here) - dots + 1] + name.lstrip(".").split(".")
            else:
                parts = name.split(".")
            if parts[0] not in ("plant_sim", "drivers", "scanctl"):
                continue
            target = REPO.joinpath(*parts)
            if not (target.with_suffix(".py").is_file() or (target / "__init__.py").is_file()):
                bad.append(f"{rel}: {name}")
    assert not bad, bad


# built from pieces, so this file does not match itself
OUTSIDE = re.compile("|".join([r"(?-i:DESIGN" + r"\.md)", "closing" + " note", r"\bissue" + r"\s+\d+",
                               r"\bthe issue" + "'s", r"\(" + "iss" + r"ue\b"]), re.I)


def test_no_text_points_outside_the_repository():
    files = [*DOCS, *source_files(), *(REPO / "configs").rglob("*.yaml")]
    hits = [f"{p.relative_to(REPO)}:{n}: {line.strip()}"
            for p in files for n, line in enumerate(p.read_text().splitlines(), 1) if OUTSIDE.search(line)]
    assert not hits, "\n".join(hits)


def schema_keys(schema: dict) -> set[str]:
    """The keys a section's schema declares (through ``anyOf`` / ``oneOf`` / ``allOf``)."""
    out = set(schema.get("properties", {}))
    for alt in ("anyOf", "oneOf", "allOf"):
        for sub in schema.get(alt, []):
            if isinstance(sub, dict):
                out |= schema_keys(sub)
    return out


def test_the_configuration_reference_names_every_section_and_key():
    """Every section of the job and scanner schemas, and every key of each, is in
    docs/configuration.md (the schemas come from the same declarations the loaders check with)."""
    from scanctl.config.job import job_schema
    from scanctl.config.scanner import scanner_schema

    text = (REPO / "docs" / "configuration.md").read_text()
    named = set(re.findall(r"`([\w.]+)`", text))
    missing = []
    for what, schema in (("job", job_schema()), ("scanner", scanner_schema())):
        for section, sub in schema["properties"].items():
            missing += [f"{what}: {section}"] if section not in named else []
            missing += [f"{what}: {section}.{key}" for key in sorted(schema_keys(sub)) if key not in named]
    assert not missing, f"not in docs/configuration.md: {missing}"


PYTHON_BLOCK = re.compile(r"^```python[ \t]*\n(.*?)^```", re.M | re.S)


def test_the_python_snippets_name_what_the_package_exports():
    """Every ``scanctl.<name>`` and ``from scanctl... import <name>`` of a ```` ```python ```` block
    exists (the snippets are not run: they need a daemon or a run)."""
    import ast
    import importlib

    import scanctl

    missing = []
    for page in DOCS:
        for body in PYTHON_BLOCK.findall(page.read_text()):
            tree = ast.parse(body)
            for node in ast.walk(tree):
                if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("scanctl"):
                    mod = importlib.import_module(node.module)
                    missing += [f"{page.name}: {node.module}.{a.name}" for a in node.names
                                if not hasattr(mod, a.name)]
                elif (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                      and node.value.id == "scanctl" and not hasattr(scanctl, node.attr)):
                    missing.append(f"{page.name}: scanctl.{node.attr}")
    assert not missing, missing
