# The documentation site: `make docs` builds it into out/site with warnings as errors (mkdocs build --strict).
# Everything is local: no CDN, no web fonts, no network at build time (API pages by static analysis of src/).
site_name: stochmpc
site_description: Stochastic MPC of linear systems with chance constraints
docs_dir: docs
site_dir: out/site
strict: true
use_directory_urls: false        # the site opens from disk (file://) as well as from a server

theme:
  name: material
  font: false                    # no Google Fonts request: the system fonts
  features:
    - navigation.sections
    - navigation.top
    - toc.follow
    - content.code.copy

extra:
  generator: false               # no "Made with" link in the footer

nav:
  - Getting started: index.md
  - Tutorials:
      - Your own plant: tutorials/own-plant.md
      - A network: tutorials/network.md
      - A fleet: tutorials/fleet.md
      - Checking a chance constraint at scale: tutorials/at-scale.md
  - Case files: case-files.md
  - Methods: methods.md
  - API reference:
      - api/index.md
      - Model and noise: api/model.md
      - Chance toolkit: api/chance.md
      - Sets: api/sets.md
      - Design: api/design.md
      - Controllers: api/controllers.md
      - Simulation and Monte Carlo: api/simulation.md
      - Cases: api/cases.md
  - Thesis and departures: thesis-and-departures.md
  - Distributed p-SMPC on coupled plants: distributed-transforms.md
  - Hard actuator limits: hard-limits.md
  - Performance: performance.md
  # Changelog: added by docs/hooks.py when CHANGELOG.md exists at the repository root

hooks:
  - docs/hooks.py
exclude_docs: |
  hooks.py
  griffe_ext.py

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight:
      use_pygments: true
  - pymdownx.inlinehilite
  - pymdownx.superfences

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            allow_inspection: false      # static analysis only: nothing is imported (no numba compile)
            docstring_style: numpy
            docstring_section_style: table
            show_root_heading: true
            show_root_full_path: false
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            heading_level: 3
            members_order: source
            filters: ["!^_"]
            inherited_members: true
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: true
            show_source: false
            show_if_no_docstring: false
            extensions:
              - docs/griffe_ext.py:SphinxRoles
              - docs/griffe_ext.py:HorizonAlias
              - griffe_inherited_docstrings
