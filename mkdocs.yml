# The documentation site: the design pages of docs/, the API reference rendered from the
# docstrings (mkdocstrings, which reads the source without importing it), and the notebooks
# as pages (docs/reference/hooks.py converts them; nothing is executed).
# `make docs` builds it strictly into site/; tests/test_api_site.py builds it in CI.
site_name: momobs-jax
site_description: Momentum observers for robots, in JAX
docs_dir: docs
site_dir: site
strict: true
# Warnings, so that strict mode fails on them: a page of docs/ left out of the navigation, a
# link to a missing heading, a link MkDocs cannot read.
validation:
  nav:
    omitted_files: warn
  links:
    anchors: warn
    unrecognized_links: warn
theme:
  name: mkdocs
  navigation_depth: 3
exclude_docs: |
  reference/*.py
hooks:
  - docs/reference/hooks.py
nav:
  - Home: README.md
  # a design page of docs/ not listed here is added at the end of this section (hooks.py)
  - Design:
      - API contract: api.md
      - Dynamics: dynamics.md
      - Observers: observers.md
      - Theory: theory.md
      - Detection: detection.md
      - Logs: logs.md
      - Export: export.md
      - Environment: environment.md
  - API reference:
      - reference/index.md
      - Observers: reference/observers.md
      - Robots: reference/robots.md
      - Simulation and estimation: reference/simulation.md
      - Theory: reference/theory.md
      - Studies: reference/studies.md
      - Contact: reference/contact.md
      - momobs_jax.detection: reference/detection.md
      - momobs_jax.tuning: reference/tuning.md
      - momobs_jax.export: reference/export.md
      - momobs_jax.logs: reference/logs.md
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
  - admonition
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/reference/hooks.py:ExampleSections
            # The docstrings give types in the signatures, not again in Args, and document
            # arguments that share a meaning together (`q, qd: ...`).
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            docstring_style: google
            filters: public
            members_order: [__all__, source]
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            show_submodules: false
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            heading_level: 2
            show_if_no_docstring: true
