"""The site's adapters, named in mkdocs.yml.

MkDocs hook (`hooks:`):

- the notebooks as pages, without executing them: each `notebooks/NN_name.py` (jupytext percent
  format) becomes `notebooks/NN_name.md`, its `# %% [markdown]` cells as Markdown (the leading
  `# ` taken off), its code cells as fenced Python blocks; generated at build time, so they
  cannot drift from the notebooks (`make notebooks` is what executes them);
- the navigation completed: those pages, and any design page of docs/ that mkdocs.yml omits;
- links from docs/ to repository files outside it, which the site cannot serve, as their path.

Griffe extension (mkdocstrings' `extensions:`): the docstrings head their doctests
`Example:`, which Google style allows beside `Examples:`; Griffe reads only the plural as the
examples section (the singular would be an admonition, its `>>>` lines nested quotes). Their
Sphinx roles (`:func:` and the like) become code, as they would otherwise show literally.
"""

import re
from pathlib import Path

import griffe
from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = ROOT / "notebooks"


def percent_to_markdown(text: str) -> str:
    """A jupytext percent-format script as Markdown: prose cells as text, code cells fenced."""
    cells: list[tuple[str, list[str]]] = []
    for line in text.splitlines():
        if line.startswith("# %%"):
            cells.append(("markdown" if "[markdown]" in line else "code", []))
        elif cells:
            cells[-1][1].append(line)
        elif line.strip():
            cells.append(("code", [line]))  # code before the first marker
    parts = []
    for kind, lines in cells:
        while lines and not lines[-1].strip():
            lines.pop()
        while lines and not lines[0].strip():
            lines.pop(0)
        if not lines:
            continue
        if kind == "markdown":
            parts.append(
                "\n".join(line[2:] if line.startswith("# ") else line[1:] for line in lines)
            )
        else:
            parts.append("```python\n" + "\n".join(lines) + "\n```")
    return "\n\n".join(parts) + "\n"


# A Markdown link's target: `[text](target)`.
LINK = re.compile(r"\[([^\]]*)\]\(([^)\s]+)\)")


def on_page_markdown(markdown: str, page, config, files) -> str:
    """Links from docs/ to files of the repository outside it (they work when the Markdown is
    read in the repository) become the file's path as text; any other link is left for MkDocs
    to check, so a broken one still fails the strict build."""
    docs = Path(config["docs_dir"]).resolve()
    here = (docs / page.file.src_path).parent

    def outside(match: re.Match) -> str:
        text, target = match.groups()
        if "://" in target:
            return match.group(0)
        path = (here / target.split("#")[0]).resolve()
        if path.is_relative_to(docs) or not path.is_file() or not path.is_relative_to(ROOT):
            return match.group(0)
        rel = path.relative_to(ROOT).as_posix()
        return text if rel in text else f"{text} (`{rel}`)"

    return LINK.sub(outside, markdown)


def notebook_paths() -> list[Path]:
    return sorted(NOTEBOOKS.glob("[0-9]*.py"))


def on_config(config):
    """Completes the navigation: a design page of docs/ that mkdocs.yml does not list is added
    to its "Design" section (titled by its heading), and a "Notebooks" section lists one page
    per notebook."""
    design = next(item["Design"] for item in config["nav"] if "Design" in item)
    listed = {next(iter(entry.values())) if isinstance(entry, dict) else entry for entry in design}
    for doc in sorted(Path(config["docs_dir"]).glob("*.md")):
        if doc.name != "README.md" and doc.name not in listed:
            design.append(doc.name)
    pages = [f"notebooks/{path.stem}.md" for path in notebook_paths()]
    config["nav"].append({"Notebooks": pages})
    return config


def on_files(files: Files, config) -> Files:
    for path in notebook_paths():
        files.append(
            File.generated(
                config,
                f"notebooks/{path.stem}.md",
                content=percent_to_markdown(path.read_text(encoding="utf-8")),
            )
        )
    return files


# A Sphinx cross-reference role: :func:`name`, :class:`~module.Name`, ...
ROLE = re.compile(r":(?:func|class|mod|meth|attr|data|exc|obj):`~?([^`]+)`")


class ExampleSections(griffe.Extension):
    """Reads a docstring's `Example:` section as Griffe's `Examples:`, its roles as code."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: object) -> None:
        if obj.docstring is not None:
            text = re.sub(r"^Example:$", "Examples:", obj.docstring.value, flags=re.MULTILINE)
            obj.docstring.value = ROLE.sub(r"`\1`", text)
