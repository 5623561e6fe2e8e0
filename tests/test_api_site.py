"""The documentation site (mkdocs.yml, `make docs`) builds with no warning, and its API
reference has an entry for every public name: those of ``momobs_jax.__all__`` and of the
``__all__`` of every public subpackage that defines one. A name added to an ``__all__`` fails
here until docs/reference/ renders it (a page, or a line ``::: momobs_jax.NAME``)."""

import importlib
import importlib.util
import pkgutil
import re
import subprocess
import sys
from html import escape
from pathlib import Path

import pytest

import momobs_jax

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9]*.py"))

# A public name whose identifier Griffe gives to something else, and the entry that renders it.
# `momobs_jax.tuning.loss` is the function, which shadows its own module's name in the package.
RENDERED_AS = {"momobs_jax.tuning.loss": "momobs_jax.tuning.loss.loss"}


def public_names() -> list[str]:
    """Every public name, fully qualified: `momobs_jax.X` and `momobs_jax.SUB.X`."""
    spaces = [momobs_jax]
    for info in pkgutil.iter_modules(momobs_jax.__path__):
        if info.ispkg and not info.name.startswith("_"):
            sub = importlib.import_module(f"momobs_jax.{info.name}")
            if hasattr(sub, "__all__"):
                spaces.append(sub)
    return [f"{space.__name__}.{name}" for space in spaces for name in space.__all__]


def anchors(site: Path) -> set[str]:
    """The ids of the site's API entries (mkdocstrings gives each the identifier it renders)."""
    found: set[str] = set()
    for page in site.rglob("*.html"):
        found |= set(re.findall(r'\bid="(momobs_jax[\w.]*)"', page.read_text(encoding="utf-8")))
    return found


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    done = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    return out


@pytest.mark.slow
def test_every_public_name_has_an_entry(site):
    names = public_names()
    assert len(names) > 150 and "momobs_jax.observe" in names  # the namespaces were found
    ids = anchors(site)
    missing = [name for name in names if RENDERED_AS.get(name, name) not in ids]
    assert not missing, (
        f"public names without an entry in the site: {missing}; add a line `::: NAME` to a "
        "page of docs/reference/ (a subpackage's new __all__: a page `::: momobs_jax.SUB`, "
        "listed in mkdocs.yml)"
    )


@pytest.mark.slow
def test_design_pages_and_notebooks_are_pages(site):
    for doc in (ROOT / "docs").glob("*.md"):
        page = "index.html" if doc.stem == "README" else f"{doc.stem}/index.html"
        assert (site / page).is_file(), doc.name
    assert len(NOTEBOOKS) == 10
    for notebook in NOTEBOOKS:
        text = notebook.read_text(encoding="utf-8")
        html = (site / "notebooks" / notebook.stem / "index.html").read_text(encoding="utf-8")
        title = text.splitlines()[1].removeprefix("# # ")
        assert f"{escape(title, quote=False)}<a" in html, notebook.name  # its heading
        code_cells = len(re.findall(r"^# %%$", text, flags=re.MULTILINE))
        assert html.count('<code class="language-python">') == code_cells, notebook.name


@pytest.mark.slow
def test_examples_and_roles_render(site):
    """`Example:` sections are doctests (highlighted prompts, not nested quotes) and Sphinx
    roles are code (docs/reference/hooks.py's Griffe extension)."""
    html = (site / "reference/observers/index.html").read_text(encoding="utf-8")
    observe = html[html.index('id="momobs_jax.observe"') :]
    observe = observe[: observe.index('class="doc doc-heading"', 30)]
    assert '<span class="gp">&gt;&gt;&gt; </span>' in observe
    assert "<blockquote>" not in observe
    for page in (site / "reference").rglob("*.html"):
        text = page.read_text(encoding="utf-8")
        assert not re.search(r":(func|class|mod|meth|attr|data|exc|obj):<code>", text), page


def _hooks():
    spec = importlib.util.spec_from_file_location("site_hooks", ROOT / "docs/reference/hooks.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_percent_notebook_to_markdown():
    text = "# %% [markdown]\n# # Title\n#\n# Some *prose*.\n\n# %%\nx = 1\n\nprint(x)\n\n"
    assert _hooks().percent_to_markdown(text) == (
        "# Title\n\nSome *prose*.\n\n```python\nx = 1\n\nprint(x)\n```\n"
    )
