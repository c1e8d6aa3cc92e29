"""The project's text points at things that exist.

Four checks, all static (the project is parsed, never imported, so they take a few seconds at most):

- every relative link of the Markdown files (README, ``docs/``, the rooms' READMEs) names a file or
  folder of the repository;
- every dotted ``pointact.x.y`` / ``pointact_client.x`` reference in the source's docstrings,
  comments and Markdown names a module of the repository and, where it goes on past the module, a
  name that module defines (a top-level ``def``/``class``/assignment/import, or a member of a
  top-level class);
- every repository path the text names (``benchmarks/_baseline.py``, ``ptv3/README.md``) exists,
  read from the repository root, ``src/``, ``src/pointact/``, ``tests/`` or the citing file's folder;
- no text cites a file that lives outside the repository (``DESIGN.md``, ``STYLE.md``): the facts
  the code relies on are in ``docs/architecture.md``.
"""

from __future__ import annotations

import ast
import re
import tokenize
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCE_ROOTS = {  # top-level package -> the folder that holds it
    "pointact": ROOT / "src",
    "pointact_client": ROOT / "packages" / "pointact-client" / "src",
}
PY_DIRS = ("src", "benchmarks", "examples", "packages")
MARKDOWN = ["README.md", *(str(p.relative_to(ROOT)) for p in sorted(ROOT.glob("docs/*.md"))),
            *(str(p.relative_to(ROOT)) for d in PY_DIRS for p in sorted((ROOT / d).rglob("README.md")))]

_DOTTED = re.compile(r"(?<![\w./-])((?:pointact|pointact_client)(?:\.[A-Za-z_]\w*)+)")
_LINK = re.compile(r"\]\(([^)\s]+)\)")
#: dotted names that are not modules: the plugin entry-point group and two file-format tags
NOT_MODULES = frozenset({"pointact.plugins", "pointact.episode_store", "pointact.calibration"})
_PATH = re.compile(r"(?<![\w./<>{}*-])((?:\.\./)?[\w.-]+(?:/[\w.-]+)+\.(?:py|md|json|sh|toml|txt|yaml))\b")
#: paths that are not this repository's files: what the tools write, and other projects' files
NOT_REPOSITORY_PATHS = frozenset({
    "eval/results.json", "meta/info.json", "meta/stats.json", "OUT/meta/info.json", "OUT/meta/stats.json",  # outputs
    ".venv-lerobot/constraints.txt",  # written by tests/side_envs.py
    "benchmarks/results/eo1_inference.json", "OUT/paper_scale.json",  # written by the benchmarks
    "configs/video.py",  # huggingface/lerobot
    "eo/model/modeling_eo1.py",  # the EO-1 authors' repository
    "tests/test_toy_reach.py",  # a plugin's own layout, drawn in docs/extending.md
})
_OUTSIDE = re.compile(r"\b(DESIGN\.md|STYLE\.md)")


def _python_files() -> list[Path]:
    return sorted(p for d in PY_DIRS for p in (ROOT / d).rglob("*.py") if ".venv" not in p.parts)


def _text_of_python(path: Path) -> str:
    """Docstrings, other string literals and comments of a Python file, one per line."""
    parts = []
    with path.open("rb") as f:
        for tok in tokenize.tokenize(f.readline):
            if tok.type in (tokenize.COMMENT, tokenize.STRING):
                parts.append(tok.string)
    return "\n".join(parts)


@cache
def _module_file(dotted: str) -> Path | None:
    top, *rest = dotted.split(".")
    base = SOURCE_ROOTS[top].joinpath(top, *rest)
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


@cache
def _names_of(path: Path) -> tuple[frozenset[str], dict[str, frozenset[str]]]:
    """Top-level names a module defines, and the member names of its top-level classes."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: set[str] = set()
    members: dict[str, frozenset[str]] = {}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        if isinstance(node, ast.ClassDef):
            inner = set()
            for item in node.body:
                if isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    inner.add(item.name)
                elif isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name):
                    inner.add(item.target.id)
                elif isinstance(item, ast.Assign):
                    inner.update(t.id for t in item.targets if isinstance(t, ast.Name))
            members[node.name] = frozenset(inner)
        elif isinstance(node, ast.Assign):
            if path.name == "__init__.py":  # lazy exports: `__all__` or a name -> submodule table
                names.update(e.value for e in ast.walk(node.value)
                             if isinstance(e, ast.Constant) and isinstance(e.value, str))
            for target in node.targets:
                for leaf in ast.walk(target):
                    if isinstance(leaf, ast.Name):
                        names.add(leaf.id)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
        elif isinstance(node, (ast.If, ast.Try)):  # names bound under `if TYPE_CHECKING:` / `try: import`
            for leaf in ast.walk(node):
                if isinstance(leaf, (ast.Import, ast.ImportFrom)):
                    names.update((a.asname or a.name).split(".")[0] for a in leaf.names)
                elif isinstance(leaf, (ast.FunctionDef, ast.ClassDef)):
                    names.add(leaf.name)
                elif isinstance(leaf, ast.Name) and isinstance(leaf.ctx, ast.Store):
                    names.add(leaf.id)
    return frozenset(names), members


def unresolved_reference(dotted: str) -> str | None:
    """Why ``dotted`` (``pointact.a.b.Name.member``) names nothing, or None when it resolves."""
    if dotted == "pointact.client" or dotted.startswith("pointact.client."):
        dotted = "pointact_client" + dotted[len("pointact.client"):]  # the same module objects
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        module = _module_file(".".join(parts[:cut]))
        if module is not None:
            break
    else:
        return "no such package"
    rest = parts[cut:]
    if not rest:
        return None
    if module.name == "__init__.py" and ((module.parent / rest[0]).is_dir()
                                         or module.with_name(rest[0] + ".py").is_file()):
        return f"no module {'.'.join(parts[:cut + 1])}"  # a module path that is only partly there
    names, members = _names_of(module)
    if rest[0] not in names:
        return f"{module.relative_to(ROOT)} defines no {rest[0]!r}"
    if len(rest) > 1 and rest[0] in members and rest[1] not in members[rest[0]]:
        return f"class {rest[0]} in {module.relative_to(ROOT)} has no member {rest[1]!r}"
    return None


def _references(text: str) -> set[str]:
    # a trailing dot ends a sentence, `pointact.x.` never names anything
    return {m.rstrip(".") for m in _DOTTED.findall(text)} - NOT_MODULES


@cache
def _all_texts() -> tuple[tuple[str, str], ...]:
    texts = [(str(p.relative_to(ROOT)), _text_of_python(p)) for p in _python_files()]
    texts += [(name, (ROOT / name).read_text(encoding="utf-8")) for name in MARKDOWN]
    return tuple(texts)


def test_markdown_relative_links_resolve():
    broken = []
    for name in MARKDOWN:
        md = ROOT / name
        for target in _LINK.findall(md.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue  # web links and in-page anchors
            path = target.split("#", 1)[0]
            if not (md.parent / path).exists():
                broken.append(f"{name}: ({target})")
    assert not broken, "relative links that name no file:\n" + "\n".join(broken)


def test_dotted_module_references_resolve():
    broken = []
    for name, text in _all_texts():
        for ref in sorted(_references(text)):
            why = unresolved_reference(ref)
            if why is not None:
                broken.append(f"{name}: {ref} ({why})")
    assert not broken, "references to modules or names that do not exist:\n" + "\n".join(broken)


def test_no_citation_of_files_outside_the_repository():
    cited = [f"{name}: {m}" for name, text in _all_texts() for m in _OUTSIDE.findall(text)]
    assert not cited, ("the project's text cites files that are not in the repository (put the fact in "
                       "docs/architecture.md and cite that):\n" + "\n".join(cited))


def test_named_repository_paths_exist():
    missing = []
    for name, text in _all_texts():
        bases = (ROOT, ROOT / "src", ROOT / "src" / "pointact", ROOT / "tests", (ROOT / name).parent)
        for path in sorted(set(_PATH.findall(text)) - NOT_REPOSITORY_PATHS):
            if not any((base / path).exists() for base in bases):
                missing.append(f"{name}: {path}")
    assert not missing, "paths that name no file of the repository:\n" + "\n".join(missing)


@pytest.mark.parametrize("ref, ok", [
    ("pointact.geometry", True),
    ("pointact.serve.runner.PolicyRunner", True),
    ("pointact.serve.no_such_module", False),
    ("pointact.serve.runner.NoSuchName", False),
    ("pointact_client.runtime.run_episode", True),
])
def test_the_checker_tells_real_from_missing(ref, ok):
    assert (unresolved_reference(ref) is None) is ok
